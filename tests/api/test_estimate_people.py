"""POST /estimate?people=keypoints: people measured from MoveNet's ankles and face, each
object saying what it was measured from; refused with a fix when the model is missing."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from scenes import encode, render_person, scene_profile
from support import KITTI, REPO, serving

from app.camera.store import save_profile

POSE_MODEL = REPO / "models" / "movenet-lightning" / "movenet-lightning.onnx"
needs_pose = pytest.mark.skipif(
    not POSE_MODEL.is_file(), reason=f"no MoveNet model at {POSE_MODEL} (mohe models fetch)"
)
KITTI_FRAME = KITTI / "object" / "image_2" / "000000.png"


@pytest.fixture(scope="module")
def person_jpeg() -> bytes:
    """The astronaut stood up 1.75 m tall, 7 m ahead: a bust, no legs in view."""
    return encode(render_person(scene_profile(), distance_m=7.0, height_m=1.75))


def _post(client: TestClient, query: str, data: bytes) -> Any:
    r = client.post(f"/estimate?{query}", content=data, headers={"Content-Type": "image/jpeg"})
    assert r.status_code == 200, r.text
    return r.json()


@needs_pose
def test_without_ankles_people_keep_their_box(client: TestClient, person_jpeg: bytes) -> None:
    box = _post(client, "camera=scene", person_jpeg)
    keypoints = _post(client, "camera=scene&people=keypoints", person_jpeg)
    assert [o["measured_from"] for o in keypoints["objects"]] == ["box"] * len(box["objects"])
    strip = {"measured_from"}
    assert [{k: v for k, v in o.items() if k not in strip} for o in keypoints["objects"]] == \
        box["objects"]
    assert keypoints["timings_ms"]["pose"] > 0  # MoveNet ran on the person, found no ankle
    assert "pose" not in box["timings_ms"]
    assert client.get("/readyz").json()["models"] == ["movenet-lightning", "nanodet-m"]


def test_box_answers_are_as_before(client: TestClient, person_jpeg: bytes) -> None:
    default = _post(client, "camera=scene", person_jpeg)
    box = _post(client, "camera=scene&people=box", person_jpeg)
    for body in (default, box):
        assert all("measured_from" not in o for o in body["objects"])
        assert "pose" not in body["timings_ms"]
    assert box["objects"] == default["objects"]


@pytest.fixture
def kitti_client(
    calibrations: Path, app_for: Callable[..., FastAPI]
) -> Iterator[TestClient]:
    """An app whose calibrations include the camera of KITTI object frame 000000."""
    from app.evaluation.runner import frame_profile, object_frames

    frame = object_frames(KITTI / "object")[0]
    profile = frame_profile(frame, frame.plane_cam0).model_copy(update={"classes": ["person"]})
    save_profile(profile, calibrations / "kitti-000000.json")
    with serving(app_for()) as c:
        yield c


@needs_pose
@pytest.mark.kitti
@pytest.mark.skipif(not KITTI_FRAME.is_file(), reason=f"no KITTI object data at {KITTI}")
def test_a_walker_is_measured_from_ankle_and_face(kitti_client: TestClient) -> None:
    data = KITTI_FRAME.read_bytes()
    query = "camera=kitti-000000"
    box = _post(kitti_client, query, data)
    r = kitti_client.post(f"/estimate?{query}&people=keypoints&annotate=true", content=data)
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
    body = json.loads(r.headers["x-mohe-result"])
    walker = max(body["objects"], key=lambda o: o["confidence"])
    walker_box = max(box["objects"], key=lambda o: o["confidence"])
    assert walker["measured_from"] == "keypoints"
    # KITTI's label says 1.89 m; the foot is the lower ankle's sole, above the box bottom.
    assert walker["height_m"] == pytest.approx(1.89, abs=0.1)
    assert walker["foot_px"][1] < walker_box["foot_px"][1]
    assert body["timings_ms"]["pose"] > 0
    # The annotated frame marks the foot and head points used with red dots.
    frame = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    for u, v in (walker["foot_px"], walker["head_px"]):
        b, g, red = frame[round(v), round(u)].tolist()
        assert red > 180 and b < 90 and g < 90, (u, v, (b, g, red))


def test_a_missing_pose_model_is_refused_with_the_fix(
    app_for: Callable[..., FastAPI], person_jpeg: bytes, tmp_path: Path
) -> None:
    with serving(app_for(home=tmp_path / "empty-home")) as client:
        # Refused before the body is decoded: the body here is not even an image.
        r = client.post("/estimate?people=keypoints", content=b"not an image",
                        headers={"Content-Type": "image/jpeg"})
        assert r.status_code == 422, r.text
        body = r.json()
        assert body["error"] == "invalid_option"
        assert "people 'keypoints'" in body["detail"]
        assert "movenet-lightning.onnx" in body["detail"]
        assert "mohe models fetch" in body["detail"]
        assert client.post("/estimate", content=person_jpeg).status_code == 200


def test_an_unknown_people_value_names_the_allowed_ones(client: TestClient) -> None:
    r = client.post("/estimate?people=skeleton", content=b"x")
    assert r.status_code == 422
    detail = r.json()["detail"]
    assert "people" in detail and "'box'" in detail and "'keypoints'" in detail

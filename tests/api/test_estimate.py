"""POST /estimate: the three body forms, options, the annotated JPEG, and a known height."""

from __future__ import annotations

import base64
import json
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from scenes import ASTRONAUT_BOX, astronaut_bgr, encode, render_person, scene_profile
from support import StandInDetector, live_server, serving

import app.pipeline.frame_service as service_module
from app.core.config import Settings
from app.detection.detector import Detector

TRUE_HEIGHT_M = 1.75
TRUE_DISTANCE_M = 7.0


@pytest.fixture(scope="module")
def client(module_client: TestClient) -> TestClient:
    """The tests here only measure frames: one app serves them all."""
    return module_client


@pytest.fixture(scope="module")
def person_jpeg() -> bytes:
    frame = render_person(scene_profile(), distance_m=TRUE_DISTANCE_M, height_m=TRUE_HEIGHT_M)
    return encode(frame)


def _person(body: dict) -> dict:
    people = [o for o in body["objects"] if o["label"] == "person"]
    assert people, f"no person found: {body['objects']}"
    return max(people, key=lambda o: o["confidence"])


def test_known_height_within_5_percent(client: TestClient, person_jpeg: bytes) -> None:
    r = client.post("/estimate?camera=scene", content=person_jpeg,
                    headers={"Content-Type": "image/jpeg"})
    assert r.status_code == 200, r.text
    body = r.json()
    person = _person(body)
    assert person["in_roi"] is True
    assert person["height_m"] == pytest.approx(TRUE_HEIGHT_M, rel=0.05)
    assert person["distance_m"] == pytest.approx(TRUE_DISTANCE_M, rel=0.05)
    assert 0 < person["height_sigma_m"] < 0.1
    assert body["method"] == "vertical"
    assert body["frame"] == {"width": 1280, "height": 720}
    assert body["model"] == "nanodet-m"
    t = body["timings_ms"]
    assert set(t) >= {"decode", "preprocess", "inference", "postprocess", "geometry", "total"}
    assert 0 < t["inference"] < t["total"]


def test_body_forms_agree(client: TestClient, person_jpeg: bytes) -> None:
    raw = client.post("/estimate", content=person_jpeg, headers={"Content-Type": "image/jpeg"})
    multipart = client.post("/estimate", files={"file": ("f.jpg", person_jpeg, "image/jpeg")})
    as_json = client.post("/estimate", json={"image": base64.b64encode(person_jpeg).decode()})
    heights = [_person(r.json())["height_m"] for r in (raw, multipart, as_json)]
    assert heights[0] == heights[1] == heights[2]


def test_default_camera_used_when_left_out(client: TestClient, person_jpeg: bytes) -> None:
    r = client.post("/estimate", content=person_jpeg)
    assert r.status_code == 200
    assert r.json()["camera"] == "scene"


def test_method_mohe_on_a_rigid_ground(client: TestClient, person_jpeg: bytes) -> None:
    body = client.post("/estimate?method=mohe", content=person_jpeg).json()
    assert body["method"] == "mohe"
    # The paper's same-depth assumption: a few percent off at 4° pitch, still a height.
    assert _person(body)["height_m"] == pytest.approx(TRUE_HEIGHT_M, rel=0.08)


def test_classes_and_conf_filter(client: TestClient, person_jpeg: bytes) -> None:
    none_left = client.post("/estimate?classes=car,bus", content=person_jpeg).json()
    assert none_left["objects"] == []
    strict = client.post("/estimate?conf=0.99", content=person_jpeg).json()
    assert strict["objects"] == []


def test_annotated_jpeg(client: TestClient, person_jpeg: bytes) -> None:
    r = client.post("/estimate?annotate=1", content=person_jpeg)
    assert r.status_code == 200
    assert r.headers["content-type"] == "image/jpeg"
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (720, 1280, 3)
    result = json.loads(r.headers["X-Mohe-Result"])
    assert _person(result)["height_m"] == pytest.approx(TRUE_HEIGHT_M, rel=0.05)
    # The drawing changed the frame where the person stands.
    original = cv2.imdecode(np.frombuffer(person_jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert np.abs(img.astype(int) - original.astype(int)).max() > 100
    by_accept = client.post("/estimate", content=person_jpeg, headers={"Accept": "image/jpeg"})
    assert by_accept.headers["content-type"] == "image/jpeg"


def test_resized_frame_uses_scaled_camera(client: TestClient) -> None:
    frame = render_person(scene_profile(), distance_m=TRUE_DISTANCE_M, height_m=TRUE_HEIGHT_M)
    half = cv2.resize(frame, (640, 360), interpolation=cv2.INTER_AREA)
    body = client.post("/estimate", content=encode(half)).json()
    assert body["frame"] == {"width": 640, "height": 360}
    assert _person(body)["height_m"] == pytest.approx(TRUE_HEIGHT_M, rel=0.06)


def test_outside_roi_gets_null_height(client: TestClient) -> None:
    # The paper's scene-00 ROI covers the lower part of the frame only: a person standing
    # with their feet above it is reported, but not measured.
    x1, y1, x2, y2 = ASTRONAUT_BOX
    cut = cv2.resize(astronaut_bgr()[y1:y2, x1:x2], (140, 200), interpolation=cv2.INTER_AREA)
    frame = np.full((720, 1280, 3), 90, np.uint8)
    frame[180:380, 30:170] = cut  # foot at v = 380, left of the frame: below the horizon
    body = client.post("/estimate?camera=mohe-paper-00&conf=0.5", content=encode(frame)).json()
    assert body["objects"], body
    assert all(not o["in_roi"] for o in body["objects"])
    assert all(o["height_m"] is None and o["reason"] == "outside_roi" for o in body["objects"])
    assert all(o["distance_m"] is not None for o in body["objects"])


def test_unknown_class_refused_before_the_detector_runs(
    app_for: Callable[..., FastAPI], detector: Detector, person_jpeg: bytes
) -> None:
    counting = StandInDetector(detector)
    with serving(app_for(loader=lambda path, settings: counting)) as client:
        warm_runs = counting.runs
        r = client.post("/estimate?classes=person,unicorn", content=person_jpeg)
        assert r.status_code == 422 and "unicorn" in r.json()["detail"]
        assert counting.runs == warm_runs


def test_decoded_frames_in_memory_are_bounded(
    app_for: Callable[..., FastAPI], detector: Detector, person_jpeg: bytes,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Eight concurrent uploads: at most workers + 1 = 3 frames are decoded at once (the
    default two inference workers)."""
    live = 0
    peak = 0
    lock = threading.Lock()
    original = service_module.decode_image

    def tracked(data: bytes, **kwargs: Any) -> Any:
        nonlocal live, peak
        with lock:
            live += 1
            peak = max(peak, live)
        return original(data, **kwargs)

    def release(*args: Any, **kwargs: Any) -> Any:
        nonlocal live
        out = original_finish(*args, **kwargs)
        with lock:
            live -= 1
        return out

    original_finish = service_module.result_to_dict
    monkeypatch.setattr(service_module, "decode_image", tracked)
    monkeypatch.setattr(service_module, "result_to_dict", release)
    slow = StandInDetector(detector, delay_s=0.2)
    with live_server(app_for(loader=lambda path, settings: slow)) as url:

        def post(_: int) -> int:
            return httpx.post(f"{url}/estimate", content=person_jpeg, timeout=60).status_code

        with ThreadPoolExecutor(8) as pool:
            statuses = list(pool.map(post, range(8)))
    assert statuses == [200] * 8
    assert peak == Settings(_env_file=None).inference_workers + 1 == 3


def test_vertical_on_a_homography_camera_is_422_naming_the_ground(
    client: TestClient, person_jpeg: bytes
) -> None:
    r = client.post("/estimate?camera=mohe-paper-00&method=vertical", content=person_jpeg,
                    headers={"Content-Type": "image/jpeg"})
    assert r.status_code == 422 and r.json()["error"] == "invalid_option"
    assert "homography" in r.json()["detail"] and "auto, mohe" in r.json()["detail"]
    # The server keeps serving the same camera with a method it allows.
    assert client.post("/estimate?camera=mohe-paper-00&method=mohe", content=person_jpeg,
                       headers={"Content-Type": "image/jpeg"}).status_code == 200


def test_unknown_query_parameters_are_refused(client: TestClient, person_jpeg: bytes) -> None:
    r = client.post("/estimate?zoom=2", content=person_jpeg)
    assert r.status_code == 422 and r.json()["detail"].startswith("zoom: unknown key")


def test_curls_default_content_type_is_taken_for_an_image_body(
    client: TestClient, person_jpeg: bytes
) -> None:
    # `curl --data-binary @frame.jpg URL` without -H labels the body form-encoded.
    form = {"Content-Type": "application/x-www-form-urlencoded"}
    r = client.post("/estimate", content=person_jpeg, headers=form)
    assert r.status_code == 200 and r.json()["objects"]
    refused = client.post("/estimate", content=b"a=1&b=2", headers=form)
    assert refused.status_code == 415 and "Content-Type: image/jpeg" in refused.json()["detail"]

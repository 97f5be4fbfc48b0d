"""GET /cameras…: what a fleet dashboard sees."""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from scenes import encode, render_person, scene_profile
from support import make_settings, serving

from app.api.app import create_app
from app.camera.profile import DetectorOptions
from app.camera.store import save_profile


@pytest.fixture(scope="module")
def frame_jpeg() -> bytes:
    return encode(render_person(scene_profile(), distance_m=9.0, height_m=1.6))


def test_camera_list(client: TestClient) -> None:
    body = client.get("/cameras").json()
    assert body["default_camera"] == "scene"
    by_id = {c["id"]: c for c in body["cameras"]}
    assert set(by_id) == {"scene", "mohe-paper-00"}
    paper = by_id["mohe-paper-00"]
    assert paper["status"] == "ready" and paper["error"] is None
    assert paper["image_size"] == [1280, 720]
    assert paper["ground"] == "homography" and paper["default_method"] == "mohe"
    assert by_id["scene"]["ground"] == "mount" and by_id["scene"]["default_method"] == "vertical"
    assert by_id["scene"]["classes"] == ["person"]
    assert paper["model"] == "nanodet-m"


def test_latest_and_counters_follow_estimates(client: TestClient, frame_jpeg: bytes) -> None:
    missing = client.get("/cameras/scene/latest")
    assert missing.status_code == 404 and missing.json()["error"] == "no_result_yet"
    first = client.post("/estimate?camera=scene", content=frame_jpeg).json()
    client.post("/estimate?camera=scene", content=frame_jpeg)
    latest = client.get("/cameras/scene/latest").json()
    assert latest["objects"] == first["objects"]
    summary = client.get("/cameras/scene").json()
    assert summary["frames_processed"] == 2
    assert summary["fps_recent"] > 0
    assert client.get("/cameras/mohe-paper-00").json()["frames_processed"] == 0


@pytest.mark.parametrize("camera_id", ["nope", "..%2F..%2Fetc%2Fpasswd", "scene.json"])
def test_unknown_camera(client: TestClient, camera_id: str) -> None:
    r = client.get(f"/cameras/{camera_id}")
    assert r.status_code == 404
    assert r.json()["error"] in ("unknown_camera", "not_found")


def test_profiles_choosing_a_detector_size_get_their_own_session(tmp_path: Path) -> None:
    folder = tmp_path / "calibrations"
    folder.mkdir()
    save_profile(scene_profile(), folder / "scene.json")
    small = scene_profile().model_copy(update={"detector": DetectorOptions(input_size=320,
                                                                           input_mode="fixed")})
    save_profile(small, folder / "small.json")
    with serving(create_app(make_settings(folder))) as client:
        state = client.app.state.mohe  # type: ignore[attr-defined]
        sizes = sorted(d.info.input_size for d in state.detectors.values())
        assert sizes == [320, 416]
        assert client.get("/readyz").json()["models"] == ["nanodet-m"]
        frame = encode(render_person(scene_profile(), distance_m=7.0, height_m=1.75))
        body = client.post("/estimate?camera=small", content=frame).json()
        assert body["objects"] and client.get("/cameras/small").json()["input_mode"] == "fixed"

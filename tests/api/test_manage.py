"""Camera management without a restart: PUT, DELETE, POST /cameras/reload and SIGHUP."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi import FastAPI
from mjpeg import MjpegServer
from scenes import encode, render_person, scene_profile
from support import REPO, free_port, live_server, service_env
from videos import walking_person_frames

from app.camera.store import profile_json

KEY = "manage-key-0123"
AUTH = {"X-API-Key": KEY}


@pytest.fixture
def http(app_for: Callable[..., FastAPI]) -> Iterator[httpx.Client]:
    with live_server(app_for(api_key=KEY)) as url, \
            httpx.Client(base_url=url, headers=AUTH, timeout=60) as client:
        yield client


@pytest.fixture(scope="module")
def frame() -> bytes:
    return encode(render_person(scene_profile(), distance_m=8.0, height_m=1.7))


def _profile(**update: Any) -> dict[str, Any]:
    data: dict[str, Any] = json.loads(profile_json(scene_profile()))
    data.pop("id", None)
    data.update(update)
    return data


def test_a_camera_added_by_put_is_measurable_at_once(
    http: httpx.Client, calibrations: Path, frame: bytes
) -> None:
    r = http.put("/cameras/dock-2", json=_profile(confidence=0.3))
    assert r.status_code == 201, r.text
    assert r.json()["id"] == "dock-2" and r.json()["status"] == "ready"
    assert (calibrations / "dock-2.json").is_file()
    body = http.post("/estimate?camera=dock-2", content=frame).json()
    person = max(body["objects"], key=lambda o: o["confidence"])
    assert body["camera"] == "dock-2"
    assert person["height_m"] == pytest.approx(1.7, rel=0.05)
    # replacing it answers 200, applies at once and keeps the previous file as .bak
    r = http.put("/cameras/dock-2", json=_profile(confidence=0.9))
    assert r.status_code == 200 and r.json()["confidence"] == 0.9
    assert json.loads((calibrations / "dock-2.json.bak").read_text())["confidence"] == 0.3


def test_a_deleted_camera_leaves_no_frame_behind(http: httpx.Client, frame: bytes) -> None:
    """The web UI's kept frame goes with its camera: a camera added again under the same id
    shows no picture from its earlier life, and the deleted camera's pixels are freed."""
    assert http.put("/cameras/dock-3", json=_profile()).status_code == 201
    assert http.post("/estimate?camera=dock-3", content=frame).status_code == 200
    assert http.get("/cameras/dock-3/frame.jpg").status_code == 200
    assert http.delete("/cameras/dock-3").status_code == 204
    assert http.put("/cameras/dock-3", json=_profile()).status_code == 201
    again = http.get("/cameras/dock-3/frame.jpg")
    assert again.status_code == 404, "the re-added camera still shows the deleted one's frame"


def test_a_bad_profile_is_refused_and_the_old_one_keeps_running(
    http: httpx.Client, calibrations: Path, frame: bytes
) -> None:
    before = (calibrations / "scene.json").read_text()
    bad = _profile()
    bad["ground"]["mount"]["height_m"] = -1.5
    r = http.put("/cameras/scene", json=bad)
    assert r.status_code == 422
    assert r.json()["error"] == "invalid_profile"
    assert r.json()["detail"].startswith("ground.mount.height_m: Input should be greater than 0")
    assert (calibrations / "scene.json").read_text() == before
    assert http.post("/estimate?camera=scene", content=frame).status_code == 200
    for body, why in [(b"[1, 2]", "a camera profile is a JSON object"),
                      (b"{not json", "the body is not JSON"),
                      (json.dumps(_profile(id="other")).encode(), "does not match")]:
        r = http.put("/cameras/scene", content=body)
        assert r.status_code == 422 and why in r.json()["detail"]
    missing_model = _profile(detector={"model": "/nonexistent/model.onnx"})
    r = http.put("/cameras/scene", json=missing_model)
    assert r.status_code == 422 and r.json()["detail"].startswith("detector.model:")


@pytest.mark.parametrize("camera_id", [".hidden", "a/b", "x" * 65])
def test_camera_ids_are_file_stems(http: httpx.Client, camera_id: str) -> None:
    r = http.put(f"/cameras/{camera_id}", json=_profile())
    assert r.status_code in (404, 422)


def test_delete_removes_the_camera_and_keeps_a_backup(
    http: httpx.Client, calibrations: Path
) -> None:
    assert http.delete("/cameras/mohe-paper-00").status_code == 204
    assert http.get("/cameras/mohe-paper-00").status_code == 404
    assert not (calibrations / "mohe-paper-00.json").exists()
    assert (calibrations / "mohe-paper-00.json.bak").is_file()
    assert http.delete("/cameras/mohe-paper-00").status_code == 404


def test_reload_picks_up_changed_files(http: httpx.Client, calibrations: Path) -> None:
    (calibrations / "porch.json").write_text(profile_json(scene_profile(), "porch"))
    (calibrations / "broken.json").write_text("{}")
    report = http.post("/cameras/reload").json()
    assert report["added"] == ["broken", "porch"]
    assert "broken" in report["errors"] and "image_size" in report["errors"]["broken"]
    assert http.get("/cameras/porch").json()["status"] == "ready"


def test_management_needs_the_key(http: httpx.Client) -> None:
    anonymous = {"X-API-Key": ""}
    assert http.put("/cameras/x", json=_profile(), headers=anonymous).status_code == 401
    assert http.delete("/cameras/scene", headers=anonymous).status_code == 401
    assert http.post("/cameras/reload", headers=anonymous).status_code == 401
    assert http.get("/cameras/scene").status_code == 200


def _source_threads() -> int:
    return sum(t.name.startswith("mohe-source") for t in threading.enumerate())


def test_sources_start_and_stop_with_their_camera(http: httpx.Client) -> None:
    with MjpegServer([encode(f) for f in walking_person_frames(2)], fps=10) as camera:
        r = http.put("/cameras/gate", json=_profile(source={"url": camera.url, "fps": 2}))
        assert r.status_code == 201 and r.json()["source"]["state"] in ("connecting", "live")
        deadline = time.monotonic() + 60
        while http.get("/cameras/gate").json()["source"]["frames_measured"] < 2:
            assert time.monotonic() < deadline
            time.sleep(0.1)
        assert _source_threads() == 1
        # a new source URL restarts it; removing the source stops it
        r = http.put("/cameras/gate", json=_profile(source={"url": camera.url, "fps": 1}))
        assert r.json()["source"]["fps_target"] == 1
        assert http.put("/cameras/gate", json=_profile()).json()["source"] is None
        assert _source_threads() == 0
        http.put("/cameras/gate", json=_profile(source={"url": camera.url}))
        assert _source_threads() == 1
        assert http.delete("/cameras/gate").status_code == 204
        assert _source_threads() == 0


def test_sighup_reloads_a_running_server(calibrations: Path) -> None:
    port = free_port()
    env = service_env()
    env.update({"MOHE_PORT": str(port), "MOHE_CALIBRATIONS": str(calibrations),
                "MOHE_DEFAULT_CAMERA": "scene", "PYTHONUNBUFFERED": "1"})
    proc = subprocess.Popen([sys.executable, "-m", "app", "serve"], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 90
        while True:
            assert proc.poll() is None and time.monotonic() < deadline
            try:
                if httpx.get(f"{url}/readyz").status_code == 200:
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.2)
        assert httpx.get(f"{url}/cameras/porch").status_code == 404
        (calibrations / "porch.json").write_text(profile_json(scene_profile(), "porch"))
        proc.send_signal(signal.SIGHUP)
        while httpx.get(f"{url}/cameras/porch").status_code != 200:
            assert time.monotonic() < deadline, "SIGHUP did not reload"
            time.sleep(0.1)
        assert proc.poll() is None  # SIGHUP reloads, it does not end the server
    finally:
        proc.terminate()
        rest = proc.communicate(timeout=30)[1]
    assert "cameras reloaded" in rest

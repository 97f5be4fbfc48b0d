"""Faults at startup and at run time: a corrupt profile disables only its
camera, MOHE_STRICT and a missing model refuse to start, a detector failure costs one
request (503, counted) and the next one is served."""

from __future__ import annotations

import json
import logging
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from scenes import scene_profile
from support import (
    REPO,
    StandInDetector,
    free_port,
    live_server,
    make_settings,
    service_env,
    serving,
)
from websockets.sync.client import connect

from app.api.app import create_app
from app.camera.store import save_profile
from app.core.config import Settings
from app.detection.detector import Detector

BROKEN_PROFILES = {
    "not-json": "{ this is not json",
    "bad-field": json.dumps({**scene_profile().model_dump(mode="json"), "image_size": [-5, 0]}),
    "empty": "",
}



@pytest.fixture
def folder(tmp_path: Path) -> Path:
    """The scene camera beside three broken profiles."""
    out = tmp_path / "calibrations"
    out.mkdir()
    save_profile(scene_profile(), out / "scene.json")
    for name, text in BROKEN_PROFILES.items():
        (out / f"{name}.json").write_text(text)
    return out


def _metric(text: str, pattern: str) -> float:
    match = re.search(pattern, text, re.M)
    assert match, f"{pattern!r} not in /metrics"
    return float(match.group(1))


# --- startup ---------------------------------------------------------------------------------

def test_corrupt_profiles_show_error_and_the_others_serve(
    folder: Path, detector: Detector, frame_jpeg: bytes
) -> None:
    app = create_app(make_settings(folder), loader=lambda p, s: detector)
    with serving(app) as client:
        cameras = {c["id"]: c for c in client.get("/cameras").json()["cameras"]}
        assert cameras["scene"]["status"] == "ready"
        for name in BROKEN_PROFILES:
            assert cameras[name]["status"] == "error"
            assert cameras[name]["error"], cameras[name]
            r = client.post(f"/estimate?camera={name}", content=frame_jpeg)
            assert r.status_code == 503 and r.json()["error"] == "camera_unavailable"
            assert cameras[name]["error"][:20] in r.json()["detail"]
        assert "image_size" in cameras["bad-field"]["error"]
        ready = client.get("/readyz").json()
        assert ready["ready"] is True and ready["cameras_error"] == 3
        ok = client.post("/estimate?camera=scene", content=frame_jpeg)
        assert ok.status_code == 200 and ok.json()["objects"]
        metrics = client.get("/metrics").text
        assert _metric(metrics, r'^mohe_camera_up\{camera="not-json"\} (\S+)') == 0
        assert _metric(metrics, r'^mohe_camera_up\{camera="scene"\} (\S+)') == 1


def test_strict_mode_refuses_to_start(folder: Path, detector: Detector) -> None:
    app = create_app(make_settings(folder, strict=True), loader=lambda p, s: detector)
    with pytest.raises(ValueError, match=r"camera profile .*\.json is invalid"), TestClient(app):
        pass


def _serve(env: dict[str, str], timeout_s: float = 90) -> subprocess.CompletedProcess[str]:
    """`mohe serve` in a child process with ``env`` on top of a clean MOHE_* environment."""
    base = service_env()
    base.update({"MOHE_HOST": "127.0.0.1", "MOHE_PORT": str(free_port()), **env})
    return subprocess.run(
        [sys.executable, "-m", "app", "serve"], cwd=REPO, env=base, capture_output=True,
        text=True, timeout=timeout_s, check=False,
    )


def test_missing_model_exits_non_zero_with_a_clear_message(tmp_path: Path) -> None:
    missing = tmp_path / "models" / "nope.onnx"
    done = _serve({"MOHE_MODEL": str(missing), "MOHE_CALIBRATIONS": str(REPO / "calibrations")},
                  timeout_s=30)
    assert done.returncode != 0
    assert str(missing) in done.stderr and "not found" in done.stderr
    assert "mohe models fetch" in done.stderr
    assert "Traceback" not in done.stderr


def test_strict_serve_exits_non_zero_naming_the_profile(folder: Path) -> None:
    done = _serve({"MOHE_CALIBRATIONS": str(folder), "MOHE_STRICT": "1"})
    assert done.returncode != 0
    assert re.search(r"camera profile \S+(bad-field|empty|not-json)\.json is invalid", done.stderr)
    assert "Traceback" not in done.stderr


def test_missing_per_camera_model_leaves_that_camera_in_error(tmp_path: Path) -> None:
    folder = tmp_path / "calibrations"
    folder.mkdir()
    save_profile(scene_profile(), folder / "scene.json")
    profile = {**scene_profile().model_dump(mode="json"),
               "detector": {"model": str(REPO / "models" / "gone" / "gone.onnx")}}
    (folder / "gone.json").write_text(json.dumps(profile))
    with serving(create_app(make_settings(folder))) as client:
        gone = client.get("/cameras/gone").json()
        assert gone["status"] == "error" and re.search(r"gone\.onnx.*not found", gone["error"])
        assert client.get("/cameras/scene").json()["status"] == "ready"


def test_warm_up_failure_leaves_the_service_alive_but_not_ready(
    folder: Path, detector: Detector, frame_jpeg: bytes, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.ERROR, logger="mohe")
    broken = StandInDetector(detector)
    broken.fail_next = True
    app = create_app(make_settings(folder), loader=lambda p, s: broken)
    with TestClient(app, raise_server_exceptions=False) as client:
        deadline = time.monotonic() + 30
        while "warm-up failed" not in caplog.text:
            assert time.monotonic() < deadline, "warm-up never reported"
            time.sleep(0.05)
        assert client.get("/healthz").status_code == 200
        ready = client.get("/readyz")
        assert ready.status_code == 503 and ready.json()["ready"] is False
        r = client.post("/estimate", content=frame_jpeg)
        assert r.status_code == 503 and r.json()["error"] == "not_ready"


# --- run time --------------------------------------------------------------------------------

@pytest.fixture
def failing(folder: Path, detector: Detector) -> Iterator[tuple[str, StandInDetector]]:
    stand_in = StandInDetector(detector)
    app = create_app(make_settings(folder), loader=lambda p, s: stand_in)
    with live_server(app) as url:
        yield url, stand_in


def test_detector_failure_is_a_503_counted_and_the_next_request_served(
    failing: tuple[str, StandInDetector], frame_jpeg: bytes
) -> None:
    url, stand_in = failing
    with httpx.Client(base_url=url, timeout=30) as http:
        stand_in.fail_next = True
        r = http.post("/estimate", content=frame_jpeg)
        assert r.status_code == 503
        assert r.json()["error"] == "inference_failed" and "RuntimeError" in r.json()["detail"]
        ok = http.post("/estimate", content=frame_jpeg)
        assert ok.status_code == 200 and ok.json()["objects"]
        metrics = http.get("/metrics").text
    failures = r'^mohe_inference_failures_total\{camera="scene"\} (\S+)'
    assert _metric(metrics, failures) == 1
    assert _metric(
        metrics, r'^mohe_requests_total\{method="POST",route="/estimate",status="503"\} (\S+)'
    ) == 1


def test_detector_failure_in_a_stream_is_a_frame_error(
    failing: tuple[str, StandInDetector], frame_jpeg: bytes
) -> None:
    url, stand_in = failing
    with connect(url.replace("http://", "ws://") + "/stream", open_timeout=10) as ws:
        stand_in.fail_next = True
        ws.send(frame_jpeg)
        bad = json.loads(ws.recv(timeout=30))
        assert bad["seq"] == 1 and bad["error"]["error"] == "inference_failed"
        ws.send(frame_jpeg)
        good = json.loads(ws.recv(timeout=30))
    assert good["seq"] == 2 and good["objects"]


def test_settings_errors_name_the_variable(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MOHE_API_KEY", "short")
    with pytest.raises(ValueError, match="MOHE_API_KEY must be at least 8"):
        Settings(_env_file=None)
    done = _serve({"MOHE_PORT": "99999"}, timeout_s=30)
    assert done.returncode == 2 and "invalid settings" in done.stderr and "port" in done.stderr


def test_a_refused_api_key_is_never_printed() -> None:
    # A key too short to accept is still someone's secret: name the variable, not the value.
    done = _serve({"MOHE_API_KEY": "s3cr3t"}, timeout_s=30)
    assert done.returncode == 2 and "MOHE_API_KEY" in done.stderr
    assert "s3cr3t" not in done.stderr + done.stdout

"""Camera management under hostile or careless use: bad models, huge inputs and ROIs,
racing writes, session growth, history growth, no-op reloads and open streams.

Each test is a bounded version of an attack; the service must refuse it with a clear
error, keep serving, keep the folder consistent with what it serves, and answer /healthz
while the attack runs.
"""

from __future__ import annotations

import concurrent.futures
import json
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
from support import REPO, live_server, make_settings
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from app.api.app import create_app
from app.camera.store import profile_json
from app.core.config import Settings
from app.core.paths import DEFAULT_MODEL_PATH
from app.detection.detector import Detector
from app.pipeline.detector_sessions import DetectorSpec, load_detector
from app.pipeline.estimate import DetectorLike
from app.pipeline.service import MeasureService

KEY = "abuse-key-0123"
AUTH = {"X-API-Key": KEY}
DEFAULT = DetectorSpec(REPO / DEFAULT_MODEL_PATH)


def _profile(**update: Any) -> dict[str, Any]:
    data: dict[str, Any] = json.loads(profile_json(scene_profile()))
    data.pop("id", None)
    data.update(update)
    return data


def real_loader(detector: Detector) -> Callable[[DetectorSpec, Settings], DetectorLike]:
    """The shared session for the default spec, a real ONNX Runtime session for any other."""

    def load(spec: DetectorSpec, settings: Settings) -> DetectorLike:
        return detector if spec == DEFAULT else load_detector(spec, settings)

    return load


@pytest.fixture
def home(tmp_path: Path) -> Path:
    """A MOHE_HOME whose models folder holds a file that is not an ONNX model."""
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "broken.onnx").write_bytes(b"this is not a protobuf\n" * 100)
    return tmp_path


@pytest.fixture
def served(
    calibrations: Path, detector: Detector, home: Path
) -> Iterator[tuple[httpx.Client, FastAPI]]:
    app = create_app(make_settings(calibrations, api_key=KEY, home=home, max_sessions=3),
                     loader=real_loader(detector))
    # The races here write as fast as their threads can: no per-address write budget
    # (tests/server/test_budget.py covers it), so every answer is the race's own.
    with live_server(app, make_settings(calibrations, manage_rate=0)) as url, \
            httpx.Client(base_url=url, headers=AUTH, timeout=60) as client:
        yield client, app


@pytest.fixture
def http(served: tuple[httpx.Client, FastAPI]) -> httpx.Client:
    return served[0]


def _service(app: FastAPI) -> MeasureService:
    service: MeasureService = app.state.mohe
    return service


class HealthProbe:
    """Polls /healthz on its own connection while an attack runs; the slowest answer, s."""

    def __init__(self, base_url: str) -> None:
        self.base_url = base_url
        self.worst = 0.0
        self.failures = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        with httpx.Client(base_url=self.base_url, timeout=30) as client:
            while not self._stop.is_set():
                start = time.perf_counter()
                try:
                    ok = client.get("/healthz").status_code == 200
                except httpx.HTTPError:
                    ok = False
                self.worst = max(self.worst, time.perf_counter() - start)
                self.failures += not ok
                time.sleep(0.02)

    def __enter__(self) -> HealthProbe:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=60)


def _consistent(http: httpx.Client, calibrations: Path) -> None:
    """The folder and the service agree: one ready-or-error camera per profile file."""
    served = {c["id"] for c in http.get("/cameras").json()["cameras"]}
    files = {p.stem for p in calibrations.glob("*.json")}
    assert served == files


@pytest.mark.parametrize(("detector_options", "field"), [
    ({"model": "/etc/passwd"}, "detector.model"),
    ({"model": "broken.onnx"}, "detector.model"),
    ({"input_mode": "fixed", "input_size": 1_000_000_000}, "detector.input_size"),
    ({"input_mode": "fixed", "input_size": 8000}, "detector.input_size"),
])
def test_a_profile_naming_a_bad_detector_is_refused_before_anything_is_written(
    http: httpx.Client, calibrations: Path, home: Path, detector_options: dict[str, Any],
    field: str,
) -> None:
    if detector_options.get("model") == "broken.onnx":
        detector_options = {"model": str(home / "models" / "broken.onnx")}
    with HealthProbe(str(http.base_url)) as probe:
        start = time.monotonic()
        r = http.put("/cameras/x", json=_profile(detector=detector_options))
        took = time.monotonic() - start
    assert r.status_code == 422, r.text
    assert r.json()["error"] == "invalid_profile" and r.json()["detail"].startswith(field)
    assert took < 10 and probe.failures == 0 and probe.worst < 5
    assert not (calibrations / "x.json").exists()
    # the folder is not poisoned: every write and reload works on
    assert http.put("/cameras/y", json=_profile()).status_code == 201
    assert http.delete("/cameras/y").status_code == 204
    report = http.post("/cameras/reload")
    assert report.status_code == 200 and report.json()["errors"] == {}
    assert http.delete("/cameras/x").status_code == 404
    _consistent(http, calibrations)


def test_a_bad_model_in_the_folder_fails_only_its_camera(
    http: httpx.Client, calibrations: Path, home: Path
) -> None:
    bad = _profile(detector={"model": str(home / "models" / "broken.onnx")})
    (calibrations / "x.json").write_text(json.dumps(bad))
    huge = _profile(detector={"input_mode": "fixed", "input_size": 8000})
    (calibrations / "huge.json").write_text(json.dumps(huge))
    report = http.post("/cameras/reload")
    assert report.status_code == 200, report.text
    errors = report.json()["errors"]
    assert set(errors) == {"x", "huge"} and "detector.input_size" in errors["huge"]
    assert http.get("/cameras/x").json()["status"] == "error"
    assert http.get("/cameras/scene").json()["status"] == "ready"
    # the rest keeps changing; DELETE removes any file in the folder, loaded or not
    assert http.put("/cameras/z", json=_profile(confidence=0.4)).status_code == 201
    assert http.delete("/cameras/x").status_code == 204
    assert http.delete("/cameras/huge").status_code == 204
    assert not (calibrations / "x.json").exists()
    _consistent(http, calibrations)


def test_the_service_starts_when_one_profile_names_a_bad_model(
    calibrations: Path, detector: Detector, home: Path
) -> None:
    bad = _profile(detector={"model": str(home / "models" / "broken.onnx")})
    (calibrations / "x.json").write_text(json.dumps(bad))
    app = create_app(make_settings(calibrations, home=home), loader=real_loader(detector))
    with live_server(app) as url:
        cameras = {c["id"]: c["status"] for c in httpx.get(f"{url}/cameras").json()["cameras"]}
        assert cameras == {"scene": "ready", "mohe-paper-00": "ready", "x": "error"}
        assert httpx.get(f"{url}/readyz").status_code == 200


def _ring(n: int, cx: float = 640.0, cy: float = 500.0, r: float = 200.0) -> list[list[float]]:
    import math

    return [[round(cx + r * math.cos(2 * math.pi * i / n), 3),
             round(cy + r * math.sin(2 * math.pi * i / n), 3)] for i in range(n)]


def test_a_large_roi_is_refused_in_every_path_without_stalling(
    http: httpx.Client, calibrations: Path
) -> None:
    with HealthProbe(str(http.base_url)) as probe:
        start = time.monotonic()
        r = http.put("/cameras/x", json=_profile(roi=_ring(6000)))
        took = time.monotonic() - start
        assert r.status_code == 422 and r.json()["detail"].startswith("roi:")
        assert "256" in r.json()["detail"]
        # the same profile dropped into the folder by hand is refused by the reload
        (calibrations / "x.json").write_text(json.dumps(_profile(roi=_ring(6000))))
        start = time.monotonic()
        report = http.post("/cameras/reload").json()
        reload_took = time.monotonic() - start
    assert took < 5 and reload_took < 5, (took, reload_took)
    assert "roi" in report["errors"]["x"]
    assert probe.failures == 0 and probe.worst < 2
    # 256 vertices is the most, and it still validates quickly
    assert http.put("/cameras/y", json=_profile(roi=_ring(256))).status_code == 201


def test_concurrent_put_and_delete_of_one_camera_never_fail(
    http: httpx.Client, calibrations: Path
) -> None:
    statuses: list[int] = []

    def put(i: int) -> int:
        return http.put("/cameras/race", json=_profile(confidence=0.3 + i / 100)).status_code

    def delete(_: int) -> int:
        return http.delete("/cameras/race").status_code

    def reload(_: int) -> int:
        return http.post("/cameras/reload").status_code

    with concurrent.futures.ThreadPoolExecutor(6) as pool:
        jobs = [pool.submit(f, i) for i in range(15) for f in (put, delete, reload)]
        statuses = [j.result() for j in jobs]
    assert set(statuses) <= {200, 201, 204, 404}, statuses
    _consistent(http, calibrations)
    present = (calibrations / "race.json").exists()
    assert (http.get("/cameras/race").status_code == 200) == present


def test_detector_sessions_are_capped_and_freed(
    served: tuple[httpx.Client, FastAPI], calibrations: Path
) -> None:
    http, app = served
    service = _service(app)
    assert len(service.detectors) == 1
    for i, size in enumerate((320, 384)):
        fixed = {"input_mode": "fixed", "input_size": size}
        r = http.put(f"/cameras/s{i}", json=_profile(detector=fixed))
        assert r.status_code == 201, r.text
    assert len(service.detectors) == 3  # MOHE_MAX_SESSIONS=3 in this app
    r = http.put("/cameras/s9", json=_profile(detector={"input_mode": "fixed",
                                                         "input_size": 448}))
    assert r.status_code == 409 and r.json()["error"] == "session_limit"
    assert "MOHE_MAX_SESSIONS" in r.json()["detail"]
    assert not (calibrations / "s9.json").exists()
    # a size in use is shared, not loaded again; replacing a camera frees its old session
    same = {"input_mode": "fixed", "input_size": 320}
    assert http.put("/cameras/s9", json=_profile(detector=same)).status_code == 201
    assert len(service.detectors) == 3
    assert http.put("/cameras/s1", json=_profile()).status_code == 200
    assert len(service.detectors) == 2
    for camera in ("s0", "s9"):
        assert http.delete(f"/cameras/{camera}").status_code == 204
    assert list(service.detectors) == [DEFAULT]


def test_profile_history_is_bounded_and_text_fields_are_capped(
    app_for: Callable[..., FastAPI], calibrations: Path
) -> None:
    with live_server(app_for(api_key=KEY, profile_history=3)) as url, \
            httpx.Client(base_url=url, headers=AUTH, timeout=60) as http:
        r = http.put("/cameras/x", json=_profile(description="d" * 100_000))
        assert r.status_code == 422 and r.json()["detail"].startswith("description:")
        r = http.put("/cameras/x", json=_profile(classes=["c" * 100]))
        assert r.status_code == 422 and r.json()["detail"].startswith("classes.0:")
        for i in range(12):
            assert http.put("/cameras/x", json=_profile(description=f"v{i}")).status_code in (
                200, 201)
            if i % 3 == 2:
                assert http.delete("/cameras/x").status_code == 204
        kept = sorted(p.name for p in calibrations.glob("x.json*"))
        assert kept == ["x.json.bak", "x.json.bak.1", "x.json.bak.2"]
        # newest first: the file deleted last (v11), then the version before it
        assert json.loads((calibrations / "x.json.bak").read_text())["description"] == "v11"
        assert json.loads((calibrations / "x.json.bak.1").read_text())["description"] == "v10"


def test_a_reload_with_nothing_changed_changes_nothing(
    served: tuple[httpx.Client, FastAPI], calibrations: Path
) -> None:
    http, app = served
    frame = encode(render_person(scene_profile(), distance_m=8.0, height_m=1.7))
    with MjpegServer([frame], fps=10) as camera:
        r = http.put("/cameras/gate", json=_profile(source={"url": camera.url, "fps": 5}))
        assert r.status_code == 201, r.text
        deadline = time.monotonic() + 60
        while http.get("/cameras/gate").json()["frames_processed"] < 2:
            assert time.monotonic() < deadline
            time.sleep(0.1)
        assert http.post("/estimate?camera=scene", content=frame).status_code == 200
        before = dict(_service(app).cameras)
        workers = {w.camera_id: w for w in app.state.runtime.supervisor.manager.workers()}
        counted = http.get("/cameras/gate").json()["frames_processed"]
        first = http.post("/cameras/reload").json()
        second = http.post("/cameras/reload").json()
        assert first["changed"] == second["changed"] == []
        assert first["added"] == first["removed"] == []
        after = _service(app).cameras
        assert all(after[c] is before[c] for c in before)
        # the source was not restarted and its counters go on
        assert {w.camera_id: w for w in app.state.runtime.supervisor.manager.workers()} == workers
        assert http.get("/cameras/gate").json()["frames_processed"] >= counted
        assert http.get("/cameras/scene").json()["frames_processed"] == 1
        # a PUT of one camera leaves the others as they were
        assert http.put("/cameras/mohe-paper-00", json=json.loads(
            (calibrations / "mohe-paper-00.json").read_text())).status_code == 200
        assert _service(app).cameras["scene"] is before["scene"]
        assert _service(app).cameras["gate"] is before["gate"]
        assert _service(app).cameras["mohe-paper-00"] is before["mohe-paper-00"]
        assert http.delete("/cameras/gate").status_code == 204


def test_an_open_stream_follows_its_camera_and_closes_when_it_is_removed(
    http: httpx.Client
) -> None:
    frame = encode(render_person(scene_profile(), distance_m=8.0, height_m=1.7))
    assert http.put("/cameras/live", json=_profile()).status_code == 201
    ws_url = str(http.base_url).replace("http://", "ws://") + "/stream?camera=live"
    with connect(ws_url, max_size=None, open_timeout=10,
                 additional_headers=AUTH) as ws:
        def measure() -> list[dict[str, Any]]:
            ws.send(frame)
            objects: list[dict[str, Any]] = json.loads(ws.recv(timeout=30))["objects"]
            return objects

        assert any(o["label"] == "person" and o["in_roi"] for o in measure())
        # a changed profile applies to the next frame: an ROI away from the person
        roi = {"roi": [[0, 0], [200, 0], [200, 100], [0, 100]], "space": "undistorted"}
        assert http.put("/cameras/live/roi", json=roi).status_code == 200
        people = [o for o in measure() if o["label"] == "person"]
        assert people and not any(o["in_roi"] for o in people)
        assert http.put("/cameras/live", json=_profile(classes=["car"])).status_code == 200
        assert not any(o["label"] == "person" for o in measure())
        assert http.get("/cameras/live").json()["frames_processed"] == 3  # all counted
        assert http.delete("/cameras/live").status_code == 204
        with pytest.raises(ConnectionClosed) as info:
            ws.recv(timeout=10)
    assert info.value.rcvd is not None and info.value.rcvd.code == 4404


@pytest.mark.slow
def test_a_calibration_commit_racing_puts_and_deletes_never_fails(
    tmp_path: Path, detector: Detector
) -> None:
    truth = scene_profile(pitch_deg=8.0)
    frames = [encode(render_person(truth, distance_m=d, height_m=1.75, lateral_m=x))
              for d in (4.0, 6.0, 9.0, 13.0) for x in (-1.5, 0.5, 2.0)]
    folder = tmp_path / "calibrations"
    folder.mkdir()
    guessed = _profile(ground={"mount": {"height_m": 2.5, "pitch_deg": 0.0, "roll_deg": 0.0}},
                       detector={"input_mode": "tiles"})
    (folder / "scene.json").write_text(json.dumps(guessed))
    app = create_app(make_settings(folder, api_key=KEY), loader=lambda spec, s: detector)
    with live_server(app) as url, MjpegServer(frames[:1], fps=10) as camera, \
            httpx.Client(base_url=url, headers=AUTH, timeout=120) as http:
        calibration = "/cameras/scene/calibration"
        assert http.post(calibration, json={"height_m": 1.75, "min_aspect": 1.0}).status_code \
            == 201
        for jpeg in frames:
            assert http.post("/estimate?camera=scene", content=jpeg).status_code == 200
        assert http.get(calibration).json()["fit"] is not None
        gate = _profile(source={"url": camera.url, "fps": 5})

        def churn(i: int) -> int:
            if i % 2:
                return http.delete("/cameras/gate").status_code
            return http.put("/cameras/gate", json=gate).status_code

        with concurrent.futures.ThreadPoolExecutor(4) as pool:
            jobs = [pool.submit(churn, i) for i in range(12)]
            commit = pool.submit(http.post, calibration + "/commit")
            statuses = [j.result() for j in jobs]
            done = commit.result()
        assert done.status_code == 200, done.text
        assert set(statuses) <= {200, 201, 204, 404}, statuses
        _consistent(http, folder)
        written = json.loads((folder / "scene.json").read_text())
        assert written["calibration"]["method"] == "auto"
        assert http.get("/cameras/scene").json()["status"] == "ready"

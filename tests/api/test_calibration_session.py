"""/cameras/{id}/calibration: calibrate a running camera from the frames sent to it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from scenes import encode, render_person, scene_profile
from support import make_settings, serving

from app.api.app import create_app
from app.camera.store import load_profile, save_profile
from app.detection.detector import Detector

# The astronaut cut-out is a half-length portrait, wider than a standing person.
START = {"height_m": 1.75, "min_aspect": 1.0}
SPOTS = [(d, x) for d in (4.0, 6.0, 9.0, 13.0) for x in (-1.5, 0.5, 2.0)]


@pytest.fixture(scope="module")
def frames() -> list[bytes]:
    """The astronaut (1.75 m) at 12 places, seen by the true camera: 1.5 m up, pitch 8°."""
    truth = scene_profile(pitch_deg=8.0)
    return [encode(render_person(truth, distance_m=d, height_m=1.75, lateral_m=x))
            for d, x in SPOTS]


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    """A calibrations folder whose scene camera has the right K but a guessed mount."""
    # Tiles mode, as the README says to calibrate: the guided band is computed from the
    # mount being fitted, here a wrong guess, so it misses the heads of the far walkers
    # (13 m: confidence 0.46-0.52 from the whole-frame pass against 0.75-0.81 in tiles,
    # under the session's 0.5).
    wrong = scene_profile().model_copy(
        update={"ground": {"mount": {"height_m": 2.5, "pitch_deg": 0.0, "roll_deg": 0.0}},
                "detector": {"input_mode": "tiles"}})
    save_profile(wrong, tmp_path / "scene.json")
    return tmp_path


def test_collect_check_and_commit_a_calibration(
    folder: Path, detector: Detector, frames: list[bytes]
) -> None:
    app = create_app(make_settings(folder), loader=lambda spec, settings: detector)
    with serving(app) as client:
        url = "/cameras/scene/calibration"
        started = client.post(url, json=START)
        assert started.status_code == 201, started.text
        assert started.json()["observations"] == 0 and started.json()["fit"] is None
        assert "no observations yet" in started.json()["fit_error"]
        again = client.post(url, json=START)
        assert again.status_code == 409 and again.json()["error"] == "calibration_conflict"
        early = client.post(url + "/commit")
        assert early.status_code == 409 and "no calibration can be fitted yet" in (
            early.json()["detail"])

        for jpeg in frames:
            assert client.post("/estimate?camera=scene", content=jpeg,
                               headers={"Content-Type": "image/jpeg"}).status_code == 200
        progress = client.get(url).json()
        assert progress["frames"] == 12 and progress["observations"] >= 10
        assert progress["coverage"]["rows"] > 0.1
        fit = progress["fit"]
        assert fit is not None, progress["fit_error"]
        assert fit["height_m"] == pytest.approx(1.5, rel=0.05)
        assert fit["pitch_deg"] == pytest.approx(8.0, abs=1.0)
        assert fit["sigma"]["height_m"] > 0
        # The profile gives no lens distortion: k1 is fitted, as `mohe calibrate` fits it.
        assert fit["k1"] is not None and "k1" in fit["sigma"]
        assert fit["focal_fitted"] is False  # its K is measured, not an earlier walk's

        done = client.post(url + "/commit")
        assert done.status_code == 200, done.text
        body = done.json()
        assert body["backup"] == "scene.json.bak"
        old = json.loads((folder / "scene.json.bak").read_text())
        assert old["ground"]["mount"]["height_m"] == 2.5
        written = load_profile(folder / "scene.json")
        assert written.ground.mount is not None
        assert written.ground.mount.height_m == pytest.approx(1.5, rel=0.05)
        assert written.calibration is not None and written.calibration.method == "auto"
        # The same calibration block as `calibrate auto` writes: what the walk covered.
        assert written.calibration.coverage is not None
        assert written.calibration.posture_sigma_m is not None
        # With the lens it fitted: k1 jointly in the covariance and in the distortion.
        assert written.calibration.parameters[-1] == "k1"
        assert written.distortion.model == "plumb_bob"
        assert written.distortion.coefficients[0] == pytest.approx(fit["k1"], abs=1e-4)
        # The service measures with the new calibration at once, with its σ.
        obj = client.post("/estimate?camera=scene", content=frames[4],
                          headers={"Content-Type": "image/jpeg"}).json()["objects"][0]
        assert obj["height_m"] == pytest.approx(1.75, rel=0.06)
        assert obj["height_sigma_calibration_m"] > 0
        assert client.get(url).status_code == 404  # the session ended with the commit


def test_cancel_unknown_and_bad_requests(folder: Path, detector: Detector) -> None:
    app = create_app(make_settings(folder), loader=lambda spec, settings: detector)
    with serving(app) as client:
        url = "/cameras/scene/calibration"
        assert client.delete(url).status_code == 404
        assert client.post(url).status_code == 201  # no body: the person prior
        cancelled = client.delete(url)
        assert cancelled.status_code == 200 and cancelled.json()["cancelled"] is True
        assert client.get(url).status_code == 404
        assert client.post("/cameras/nope/calibration").status_code == 404
        bad = client.post(url, json={"height_m": 12})
        assert bad.status_code == 422 and "height_m" in bad.json()["detail"]
        bad = client.post(url, json={"classes": ["giraffe"]})
        assert bad.status_code == 422 and "giraffe" in bad.json()["detail"]
        assert (folder / "scene.json.bak").exists() is False


def test_calibration_needs_the_api_key(folder: Path, detector: Detector) -> None:
    app = create_app(make_settings(folder, api_key="calibration-key-1"),
                     loader=lambda spec, settings: detector)
    with serving(app) as client:
        url = "/cameras/scene/calibration"
        assert client.post(url).status_code == 401
        assert client.get(url).status_code == 401
        assert client.post(url + "/commit").status_code == 401
        assert client.delete(url).status_code == 401
        assert client.post(url, headers={"X-API-Key": "calibration-key-1"}).status_code == 201


def _put(client: Any, folder: Path, **changes: Any) -> dict[str, Any]:
    """PUT the scene camera: its file as it is, with ``changes``; returns the body sent."""
    data = json.loads((folder / "scene.json").read_text())
    data.update(changes)
    answer = client.put("/cameras/scene", json=data)
    assert answer.status_code in (200, 201), answer.text
    return data


def _send(client: Any, frames: list[bytes]) -> None:
    for jpeg in frames:
        assert client.post("/estimate?camera=scene", content=jpeg,
                           headers={"Content-Type": "image/jpeg"}).status_code == 200


def test_commit_merges_the_fit_into_the_current_profile(
    folder: Path, detector: Detector, frames: list[bytes]
) -> None:
    app = create_app(make_settings(folder), loader=lambda spec, settings: detector)
    with serving(app) as client:
        url = "/cameras/scene/calibration"
        assert client.post(url, json=START).status_code == 201
        _send(client, frames[:6])
        # Edited while the session runs: what the fit does not set.
        roi = [[0, 300], [1279, 300], [1279, 719], [0, 719]]
        source = {"url": "rtsp://127.0.0.1:9/entrance", "fps": 1.0}
        _put(client, folder, roi=roi, description="entrance, after the re-aim", source=source)
        _send(client, frames[6:])
        done = client.post(url + "/commit")
        assert done.status_code == 200, done.text
        written = json.loads((folder / "scene.json").read_text())
        assert written["roi"] == roi
        assert written["description"] == "entrance, after the re-aim"
        assert written["source"]["url"] == source["url"]
        assert written["ground"]["mount"]["height_m"] == pytest.approx(1.5, rel=0.05)
        assert written["calibration"]["method"] == "auto"
        body = done.json()
        # No absolute path leaves the service: the camera, and paths in its folder.
        assert body["camera"] == "scene"
        assert body["profile"] == "scene.json" and body["backup"] == "scene.json.bak"
        camera = client.get("/cameras/scene").json()
        assert camera["source"] is not None and "127.0.0.1:9/entrance" in json.dumps(
            camera["source"])


@pytest.mark.slow
def test_commit_refuses_when_the_ground_changed_meanwhile(
    folder: Path, detector: Detector, frames: list[bytes]
) -> None:
    app = create_app(make_settings(folder), loader=lambda spec, settings: detector)
    with serving(app) as client:
        url = "/cameras/scene/calibration"
        assert client.post(url, json=START).status_code == 201
        _send(client, frames)
        mount = {"height_m": 1.6, "pitch_deg": 7.0, "roll_deg": 0.5}
        _put(client, folder, ground={"mount": mount})
        refused = client.post(url + "/commit")
        assert refused.status_code == 409, refused.text
        assert "ground changed" in refused.json()["detail"]
        assert json.loads((folder / "scene.json").read_text())["ground"]["mount"] == mount
        assert client.get(url).status_code == 404  # that session has ended
        assert client.post(url, json=START).status_code == 201  # a new one starts


@pytest.mark.slow
def test_a_session_ends_with_its_camera_deleted_or_resized(
    folder: Path, detector: Detector, frames: list[bytes]
) -> None:
    app = create_app(make_settings(folder), loader=lambda spec, settings: detector)
    with serving(app) as client:
        url = "/cameras/scene/calibration"
        assert client.post(url, json=START).status_code == 201
        _send(client, frames)
        profile = json.loads((folder / "scene.json").read_text())
        assert client.delete("/cameras/scene").status_code == 204
        assert client.get(url).status_code == 404
        # Back, at half the size: the old session must not come back with it.
        half = {**profile, "image_size": [640, 360],
                "intrinsics": {"fx": 500.0, "fy": 500.0, "cx": 320.0, "cy": 180.0}}
        assert client.put("/cameras/scene", json=half).status_code == 201
        assert client.get(url).status_code == 404
        assert client.post(url + "/commit").status_code == 404
        assert json.loads((folder / "scene.json").read_text())["image_size"] == [640, 360]

        # Replaced with another image size while no request looked: ended all the same.
        assert client.post(url, json=START).status_code == 201
        assert client.put("/cameras/scene", json=profile).status_code == 200
        _send(client, frames)
        ended = client.post(url + "/commit")
        assert ended.status_code == 409 and "image_size" in ended.json()["detail"]
        assert json.loads((folder / "scene.json").read_text())["image_size"] == [1280, 720]
        assert client.get(url).status_code == 404

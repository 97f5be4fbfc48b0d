"""The calibration page's routes: the overlay geometry, an ROI saved into the profile file
(and used by the next frame), and ground markers fitted, refused or saved."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from scenes import encode, render_person, scene_profile
from support import serving

from app.calibration.ground_grid import ground_to_image
from app.camera.store import load_profile

MARKERS_XZ = [[-2.0, 4.0], [2.0, 4.0], [-3.0, 9.0], [3.0, 9.0], [0.0, 6.0], [1.0, 12.0]]


def _markers(xz: list[list[float]]) -> list[dict[str, float]]:
    pixels, ok = ground_to_image(scene_profile().geometry(), np.array(xz))
    assert ok.all()
    pairs = zip(pixels.tolist(), xz, strict=True)
    return [{"u": u, "v": v, "x": x, "z": z} for (u, v), (x, z) in pairs]


def test_geometry_of_a_pitched_camera(client: TestClient) -> None:
    body = client.get("/cameras/scene/geometry").json()
    assert body["image_size"] == [1280, 720] and body["ground"] == "mount"
    assert body["pose"] == {"height_m": 1.5, "pitch_deg": 4.0, "roll_deg": 0.0}
    v = [p[1] for p in body["horizon_px"]]
    assert max(v) - min(v) < 1e-6 and abs(v[0] - (360 - 1000 * math.tan(math.radians(4)))) < 0.1
    assert body["grid"] and body["roi"] is None and body["markers"] == []
    assert client.get("/cameras/nope/geometry").json()["error"] == "unknown_camera"


def test_an_roi_is_saved_with_a_backup_and_measures_the_next_frame(
    client: TestClient, calibrations: Path
) -> None:
    frame = encode(render_person(scene_profile(), distance_m=7.0, height_m=1.75))
    before = client.post("/estimate", content=frame, headers={"Content-Type": "image/jpeg"})
    assert before.json()["objects"][0]["height_m"] is not None
    # An ROI over the left third of the ground only: the person (centre) is now outside.
    roi = [[0.0, 719.0], [0.0, 400.0], [400.0, 400.0], [400.0, 719.0]]
    response = client.put("/cameras/scene/roi", json={"roi": roi})
    assert response.status_code == 200
    assert response.json()["roi"] == roi
    assert load_profile(calibrations / "scene.json").roi == [tuple(p) for p in roi]
    assert "roi" not in json.loads((calibrations / "scene.json.bak").read_text())
    after = client.post("/estimate", content=frame, headers={"Content-Type": "image/jpeg"})
    person = after.json()["objects"][0]
    assert person["reason"] == "outside_roi" and person["height_m"] is None

    assert client.put("/cameras/scene/roi", json={"roi": None}).status_code == 200
    assert load_profile(calibrations / "scene.json").roi is None


def test_roi_points_clicked_on_a_distorted_frame_are_undistorted(client: TestClient) -> None:
    clicked = [[100.0, 700.0], [200.0, 400.0], [1100.0, 400.0], [1200.0, 700.0]]
    body = client.put("/cameras/mohe-paper-00/roi", json={"roi": clicked, "space": "image"}).json()
    saved = np.array(body["roi"])
    assert np.abs(saved - np.array(clicked)).max() > 5  # the lens model moved them
    np.testing.assert_allclose(np.array(body["roi_px"]), clicked, atol=0.2)  # drawn where clicked
    same = client.put("/cameras/mohe-paper-00/roi", json={"roi": clicked, "space": "undistorted"})
    assert same.json()["roi"] == clicked


@pytest.mark.parametrize(
    ("roi", "status", "code", "names"),
    [
        ([[0, 0], [10, 10]], 422, "invalid_option", "roi"),
        ([[0, 0], [100, 100], [100, 0], [0, 100]], 422, "invalid_profile", "roi"),
        ([[0, 0], ["a", 1], [5, 5]], 422, "invalid_option", "roi"),
    ],
)
def test_a_bad_roi_is_refused_and_the_profile_kept(
    client: TestClient, calibrations: Path, roi: list[list[object]], status: int, code: str,
    names: str,
) -> None:
    text = (calibrations / "scene.json").read_text()
    response = client.put("/cameras/scene/roi", json={"roi": roi})
    assert response.status_code == status
    assert response.json()["error"] == code and names in response.json()["detail"]
    assert (calibrations / "scene.json").read_text() == text
    assert client.get("/cameras/scene/geometry").json()["roi"] is None


def test_markers_are_fitted_with_residuals_and_saved_on_request(
    client: TestClient, calibrations: Path
) -> None:
    markers = _markers(MARKERS_XZ)
    body = client.post("/cameras/scene/markers", json={"markers": markers}).json()
    assert body["saved"] is False
    assert abs(body["pose"]["height_m"] - 1.5) < 0.005 and abs(body["pose"]["pitch_deg"] - 4) < 0.05
    assert all(m["pose_inlier"] and m["pose_residual_px"] < 0.1 for m in body["markers"])
    assert load_profile(calibrations / "scene.json").ground.kind == "mount"  # not saved

    saved = client.post("/cameras/scene/markers", json={"markers": markers, "save": True}).json()
    assert saved["saved"] is True
    assert load_profile(calibrations / "scene.json").ground.kind == "markers"
    geometry = client.get("/cameras/scene/geometry").json()
    assert geometry["ground"] == "markers" and len(geometry["markers"]) == len(markers)
    for m in geometry["markers"]:
        assert math.dist(m["reprojected_px"], (m["u"], m["v"])) < 0.5


@pytest.mark.parametrize(
    ("xz", "detail"),
    [(MARKERS_XZ[:3], "4"), ([[0.0, 4.0], [0.0, 6.0], [0.0, 8.0], [0.0, 10.0]], "on a line")],
)
def test_poor_marker_sets_are_refused_as_the_cli_does(
    client: TestClient, xz: list[list[float]], detail: str
) -> None:
    response = client.post("/cameras/scene/markers", json={"markers": _markers(xz), "save": True})
    assert response.status_code == 422
    assert response.json()["error"] == "poor_fit" and detail in response.json()["detail"]
    assert client.get("/cameras/scene/geometry").json()["ground"] == "mount"


def test_markers_saved_as_the_ground_drop_the_old_grounds_calibration(
    app_for: Any, calibrations: Path
) -> None:
    """A fitted mount's covariance describes that mount: once markers replace the ground,
    heights must not carry the σ of a pose that is no longer used."""
    fitted = scene_profile().model_dump(mode="json", exclude_none=True)
    fitted["calibration"] = {"method": "walk", "parameters": ["height_m", "pitch_deg", "roll_deg"],
                             "covariance": [[0.01, 0, 0], [0, 0.25, 0], [0, 0, 0.25]]}
    (calibrations / "scene.json").write_text(json.dumps(fitted))
    points = {"points": [{"head_px": [640.0, 250.0], "foot_px": [640.0, 500.0]}]}
    with serving(app_for()) as client:
        before = client.post("/measure?camera=scene", json=points).json()["objects"][0]
        assert before["height_sigma_calibration_m"] > 0.01
        saved = client.post("/cameras/scene/markers",
                            json={"markers": _markers(MARKERS_XZ), "save": True})
        assert saved.status_code == 200 and saved.json()["saved"] is True
        assert load_profile(calibrations / "scene.json").calibration is None
        after = client.post("/measure?camera=scene", json=points).json()["objects"][0]
        assert after["height_sigma_calibration_m"] == 0.0
        assert abs(after["height_m"] - before["height_m"]) < 0.01  # the same camera, re-surveyed

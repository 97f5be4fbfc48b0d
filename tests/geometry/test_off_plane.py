"""The σ a height gets from the ground's unknown offset off the camera's plane."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.camera.profile import CameraProfile
from app.geometry.henet import estimate_heights
from app.geometry.off_plane import GROUND_SIGMA_AT_M, camera_height_m, off_plane_height_sigma

REPO = Path(__file__).resolve().parents[2]


def _level_camera() -> CameraProfile:
    return CameraProfile.model_validate({
        "id": "level", "image_size": [1280, 720],
        "intrinsics": {"fx": 1000.0, "fy": 1000.0, "cx": 640.0, "cy": 360.0},
        "distortion": {"model": "none", "coefficients": []},
        "ground": {"mount": {"height_m": 1.5, "pitch_deg": 0.0, "roll_deg": 0.0}},
    })


def _boxes(distances: list[float], height_m: float = 1.75) -> np.ndarray:
    z = np.array(distances)
    foot, head = 360 + 1000 * 1.5 / z, 360 + 1000 * (1.5 - height_m) / z
    return np.column_stack([600 + 0 * z, head, 640 + 0 * z, foot])


def test_on_a_rigid_mount_the_sigma_is_height_times_ground_sigma_over_camera_height() -> None:
    geometry = _level_camera().geometry()
    est = estimate_heights(_boxes([5.0, 10.0, 20.0]), geometry)
    sigma = off_plane_height_sigma(est.height_m, est.distance_m, geometry, 0.2)
    assert camera_height_m(geometry) == pytest.approx(1.5, rel=1e-9)
    expected = est.height_m * 0.2 * est.distance_m / GROUND_SIGMA_AT_M / 1.5
    np.testing.assert_allclose(sigma, expected, rtol=1e-9)
    zero = off_plane_height_sigma(est.height_m, est.distance_m, geometry, 0.0)
    assert np.all(zero == 0.0)
    with pytest.raises(ValueError, match="ground_sigma_m"):
        off_plane_height_sigma(est.height_m, est.distance_m, geometry, -1.0)


def test_on_a_free_homography_the_camera_height_comes_from_the_homography() -> None:
    """mohe-paper-01 has no mount: its height over the plane is read from H and K, and
    matches the height its own heights imply (an object's foot ray meets the plane there)."""
    data = json.loads((REPO / "calibrations" / "mohe-paper-01.json").read_text())
    profile = CameraProfile.model_validate({"id": "mohe-paper-01", **data})
    geometry = profile.geometry()
    assert geometry.pose is None
    height = camera_height_m(geometry)
    assert 0.5 < height < 3.0
    # The same camera as a mount: a level-pose profile's homography gives its height back.
    for pitch in (0.0, 8.0):
        mount = _level_camera().model_copy(deep=True)
        mount = CameraProfile.model_validate({
            **mount.model_dump(mode="json", exclude_none=True),
            "ground": {"mount": {"height_m": 2.2, "pitch_deg": pitch, "roll_deg": 1.0}}})
        assert camera_height_m(mount.geometry()) == pytest.approx(2.2, rel=1e-6)
    boxes = np.array([[600, 300, 640, 520], [600, 330, 620, 440]], np.float64)
    est = estimate_heights(boxes, geometry, method="mohe")
    sigma = off_plane_height_sigma(est.height_m, est.distance_m, geometry, 0.2)
    np.testing.assert_allclose(
        sigma, est.height_m * 0.2 * est.distance_m / GROUND_SIGMA_AT_M / height)

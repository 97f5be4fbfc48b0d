"""Undistortion and CameraGeometry.scaled_to."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.camera.store import load_profile
from app.geometry.camera import distort_points, undistort_points
from app.geometry.henet import estimate_heights

CALIBRATIONS = Path(__file__).resolve().parents[2] / "calibrations"
K = np.array([[900.0, 0, 640], [0, 905.0, 360], [0, 0, 1]])


@pytest.mark.parametrize(
    ("model", "coefficients"),
    [("plumb_bob", [-0.3, 0.08, 1e-3, -5e-4, 0.0]), ("fisheye", [0.05, -0.01, 0.002, -1e-4]),
     ("none", [])],
)
def test_undistort_inverts_distort(model: str, coefficients: list[float]) -> None:
    ideal = np.random.default_rng(1).uniform([100, 50], [1180, 670], (500, 2))
    d = np.array(coefficients)
    back = undistort_points(distort_points(ideal, K, model, d), K, model, d)  # type: ignore[arg-type]
    np.testing.assert_allclose(back, ideal, atol=1e-6)
    assert undistort_points(np.zeros((0, 2)), K, model, d).shape == (0, 2)  # type: ignore[arg-type]


@pytest.mark.parametrize("name", ["mohe-paper-00", "kitti"])
def test_scaled_geometry_gives_the_same_heights(name: str) -> None:
    g = load_profile(CALIBRATIONS / f"{name}.json").geometry()
    w, h = g.image_size
    boxes = np.array([[0.45, 0.3, 0.5, 0.85], [0.6, 0.5, 0.62, 0.7]]) * [w, h, w, h]
    half = g.scaled_to(w // 2, round(h / 2))
    sx, sy = half.image_size[0] / w, half.image_size[1] / h
    # A resize with pixel centres kept: u' = (u + 0.5) s - 0.5.
    scaled = (boxes + 0.5) * [sx, sy, sx, sy] - 0.5
    full = estimate_heights(boxes, g, sigma_px=0)
    small = estimate_heights(scaled, half, sigma_px=0)
    np.testing.assert_allclose(small.height_m, full.height_m, rtol=1e-7)
    np.testing.assert_array_equal(small.in_roi, full.in_roi)
    assert half.image_size == (w // 2, round(h / 2))


def test_scaled_to_refuses_another_aspect_ratio() -> None:
    g = load_profile(CALIBRATIONS / "kitti.json").geometry()
    with pytest.raises(ValueError, match=r"640x480.*1242x375"):
        g.scaled_to(640, 480)

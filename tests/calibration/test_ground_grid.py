"""The overlay geometry of the calibration page: ground <-> image for every shipped camera
(with its lens model), the horizon where a level or pitched camera puts it, and a grid
that stays on the ground ahead and inside the frame."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scenes import scene_profile
from support import REPO

from app.calibration.ground_grid import (
    grid_step_m,
    ground_grid,
    ground_to_image,
    horizon,
    image_to_ground,
)
from app.camera.store import load_profile

SHIPPED = sorted(p.stem for p in (REPO / "calibrations").glob("*.json"))


@pytest.mark.parametrize("camera", SHIPPED)
def test_image_to_ground_and_back_is_the_same_pixel(camera: str) -> None:
    geometry = load_profile(REPO / "calibrations" / f"{camera}.json").geometry()
    w, h = geometry.image_size
    pixels = np.array([[0.5 * w, h - 5.0], [0.2 * w, 0.9 * h], [0.8 * w, 0.8 * h]])
    ground, ahead = image_to_ground(geometry, pixels)
    assert ahead.all()
    back, ok = ground_to_image(geometry, ground)
    assert ok.all()
    np.testing.assert_allclose(back, pixels, atol=0.05)


@pytest.mark.parametrize("pitch_deg", [0.0, 4.0, 12.0])
def test_horizon_of_a_pitched_camera_is_where_trigonometry_puts_it(pitch_deg: float) -> None:
    geometry = scene_profile(pitch_deg).geometry()  # fy = 1000, cy = 360, no distortion
    line = horizon(geometry)
    assert len(line) >= 2
    np.testing.assert_allclose(line[:, 1], 360.0 - 1000.0 * math.tan(math.radians(pitch_deg)),
                               atol=1e-6)


def test_points_behind_the_camera_are_not_drawn() -> None:
    geometry = scene_profile().geometry()
    _, ok = ground_to_image(geometry, np.array([[0.0, -5.0], [0.0, 5.0], [1e3, 5.0]]))
    assert ok.tolist() == [False, True, False]  # behind; ahead; far beyond the frame's side


def test_the_grid_is_on_the_ground_ahead_and_lines_are_straight_for_a_pinhole() -> None:
    geometry = scene_profile().geometry()
    step, lines = ground_grid(geometry)
    assert step in (1.0, 2.0, 5.0)
    assert any(g.axis == "x" and g.value_m == 0.0 for g in lines)
    centre = next(g for g in lines if g.axis == "x" and g.value_m == 0.0)
    for segment in centre.segments:
        np.testing.assert_allclose(segment[:, 0], 640.0, atol=1e-6)  # x = 0 is the image centre
        assert (segment[:, 1] > 290.0).all()  # below the horizon
    for g in lines:
        for segment in g.segments:
            ground, ahead = image_to_ground(geometry, segment)
            assert ahead.all()
            np.testing.assert_allclose(ground[:, 0 if g.axis == "x" else 1], g.value_m, atol=1e-6)


def test_grid_step_grows_so_a_wide_scene_stays_readable() -> None:
    assert [grid_step_m(s) for s in (10.0, 60.0, 100.0, 250.0, 1000.0)] == [1, 1, 2, 5, 20]

"""The small-object band: where an object of the smallest height is under the reliable size."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from app.camera.profile import CameraProfile
from app.geometry.band import (
    SAMPLE_STEP_PX,
    WIDTH_RATIO,
    fit_to_roi,
    reach_heads,
    small_object_band,
)
from app.geometry.camera import CameraGeometry

F_PX, CY_PX, CAM_HEIGHT_M = 1000.0, 360.0, 1.5
STEP = SAMPLE_STEP_PX


def geometry(pitch_deg: float = 0.0, **extra: Any) -> CameraGeometry:
    """A 1280x720 camera 1.5 m above flat ground, f = 1000 px."""
    return CameraProfile.model_validate({
        "id": "band",
        "image_size": [1280, 720],
        "intrinsics": {"fx": F_PX, "fy": F_PX, "cx": 640.0, "cy": CY_PX},
        "ground": {"mount": {"height_m": CAM_HEIGHT_M, "pitch_deg": pitch_deg}},
        **extra,
    }).geometry()


@pytest.mark.parametrize(("min_height_m", "reliable_px"), [(1.0, 100.0), (1.5, 60.0)])
def test_level_camera_band_ends_where_the_object_reaches_the_reliable_size(
    min_height_m: float, reliable_px: float
) -> None:
    # Level camera: an object H tall at depth d is f·H/d px, its foot at cy + f·h/d. It is
    # under T px beyond d = f·H/T, i.e. for feet between the horizon and cy + T·h/H.
    (band,) = small_object_band(geometry(), min_height_m=min_height_m, reliable_px=reliable_px)
    x0, y0, x1, y1 = band.tolist()
    near_row = CY_PX + reliable_px * CAM_HEIGHT_M / min_height_m
    assert near_row <= y1 <= near_row + 2 * STEP
    # Above the horizon only the tops of the small objects standing just below it.
    assert CY_PX - reliable_px - 2 * STEP <= y0 <= CY_PX - reliable_px + STEP
    assert (x0, x1) == (0, 1280)


def test_band_follows_the_horizon_when_the_camera_pitches() -> None:
    level = small_object_band(geometry(0.0), min_height_m=1.0, reliable_px=100.0)[0]
    pitched = small_object_band(geometry(6.0), min_height_m=1.0, reliable_px=100.0)[0]
    horizon_shift_px = F_PX * np.tan(np.radians(6.0))  # the horizon rises by f·tan(pitch)
    assert level[1] - pitched[1] == pytest.approx(horizon_shift_px, abs=2 * STEP)


def test_nothing_outside_the_roi_is_banded() -> None:
    # ROI: the right half below the horizon. Feet left of it never count; objects standing
    # at its left edge keep up to WIDTH_RATIO/2 of their height beyond it.
    roi = [[640.0, 360.0], [1280.0, 360.0], [1280.0, 720.0], [640.0, 720.0]]
    (band,) = small_object_band(geometry(roi=roi), min_height_m=1.0, reliable_px=100.0)
    margin = WIDTH_RATIO / 2 * 100.0 + 2 * STEP
    assert 640 - margin <= band[0] <= 640 - WIDTH_RATIO / 2 * 100.0
    assert band[2] == 1280


def test_camera_looking_down_at_near_ground_needs_no_band() -> None:
    # Pitched 60 degrees down: the horizon is above the frame and the farthest visible
    # ground is under 2 m away, where a 1 m object is hundreds of pixels tall.
    band = small_object_band(geometry(60.0), min_height_m=1.0, reliable_px=100.0)
    assert band.shape == (0, 4)


@pytest.mark.parametrize(("kwargs", "name"), [
    ({"min_height_m": 0.0, "reliable_px": 100.0}, "min_height_m"),
    ({"min_height_m": 1.0, "reliable_px": float("nan")}, "reliable_px"),
])
def test_bad_arguments_are_named(kwargs: dict[str, float], name: str) -> None:
    with pytest.raises(ValueError, match=name):
        small_object_band(geometry(), **kwargs)


def test_the_top_reaches_the_head_of_a_taller_object_than_the_camera() -> None:
    # Level camera 1.5 m up: an object h tall with its foot at row v has its head at
    # cy - (h - 1.5)·(v - cy)/1.5, above the horizon when h > 1.5 m and the higher the
    # nearer it stands; the region's top must hold the head of its lowest foot row.
    region = np.array([[0, 400, 1280, 500]])
    (got,) = reach_heads(geometry(), region, max_height_m=2.3)
    lowest_foot = 496.0  # the last sampled row inside the region
    head = CY_PX - (2.3 - CAM_HEIGHT_M) * (lowest_foot - CY_PX) / CAM_HEIGHT_M
    assert head - 2 * STEP <= got[1] <= head
    assert got[[0, 2, 3]].tolist() == [0, 1280, 500]
    # A short object only needs its own few rows above the region's top foot row.
    (short,) = reach_heads(geometry(), region, max_height_m=0.2)
    assert 400 - 2 * STEP <= short[1] <= 400


def test_the_roi_narrows_the_columns_and_keeps_the_rows() -> None:
    roi = [[640.0, 360.0], [1280.0, 360.0], [1280.0, 720.0], [640.0, 720.0]]
    region = np.array([[0, 200, 1280, 600]])
    (got,) = fit_to_roi(geometry(roi=roi), region, max_height_m=1.0)
    assert got[1] == 200 and got[3] == 600 and got[2] == 1280
    # An object at the ROI's left edge keeps its width beside it, no more than the widest
    # (the nearest foot's) object needs.
    assert 0 < got[0] < 640
    # A region no foot of the ROI stands in is dropped; without an ROI nothing changes.
    far_left = np.array([[0, 400, 300, 600]])
    assert fit_to_roi(geometry(roi=roi), far_left, max_height_m=1.0).shape == (0, 4)
    assert fit_to_roi(geometry(), far_left, max_height_m=1.0).tolist() == far_left.tolist()

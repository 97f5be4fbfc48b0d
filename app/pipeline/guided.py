"""Geometry-guided tiles: the camera says where small objects can be, the detector runs there.

``guided`` input mode = one downscaled whole-frame pass + native-resolution regions over
the band of the frame where an object of the smallest class of interest would be under
the detector's reliable size at the whole-frame pass's scale (``app.geometry.band``).
This module only joins the two: the detector's model size and reliable size on one side,
the camera geometry and the profile's minimum object height on the other.
"""

from __future__ import annotations

import dataclasses
import math
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from app.detection.detector import RELIABLE_HEIGHT_PX
from app.geometry.band import fit_to_roi, reach_heads, small_object_band
from app.geometry.camera import CameraGeometry
from app.pipeline.plausibility import rules_for

if TYPE_CHECKING:
    from app.camera.profile import CameraProfile

#: The smallest object of interest by default, metres: a child, a crouching adult, a low
#: car (1.4 m) all stand taller; a profile sets its own (detector.min_object_height_m).
MIN_OBJECT_HEIGHT_M = 1.0


def tallest_object_m(profile: CameraProfile) -> float | None:
    """The tallest plausible height, metres, of the camera's classes of interest (its
    plausibility ranges); a profile naming no classes measures everything, and its band
    reaches for people (the tallest plausible person), not for the rare tall class (an
    airplane's 25 m would tile the whole frame). None: no class has a range."""
    ranges = rules_for(profile).ranges_m
    names = profile.classes if profile.classes is not None else ["person"]
    highs = [bounds[1] for name in names if (bounds := ranges.get(name)) is not None]
    return max(highs) if highs else None


def reliable_frame_px(width: int, height: int, model_px: int) -> float:
    """The detector's reliable object height in frame px when the whole frame is shrunk to
    ``model_px`` on its long side (the whole-frame pass)."""
    return RELIABLE_HEIGHT_PX * max(width, height) / model_px


@lru_cache(maxsize=64)
def guided_regions(
    geometry: CameraGeometry,
    width: int,
    height: int,
    model_px: int,
    min_height_m: float,
    *,
    dynamic: bool = True,
    max_height_m: float | None = None,
) -> npt.NDArray[np.int64]:
    """(K, 4) int64 frame px rectangles to run at native resolution for a width x height
    frame of this camera (``geometry`` at the profile's size; K = 0 or 1).

    dynamic: the model takes any input size, so the band runs as one input of its own size
    and is grown down by the reliable size (``grow_below``); a fixed-size model runs
    model-size tiles, and the band is grown to the full tile rows it pays for anyway
    (``fill_tile_rows``).
    max_height_m: the tallest plausible object of interest, metres; the band's top is
    raised until such an object standing on any foot of the band has its head inside
    (``reach_heads``). None: no raise.
    The rows are those of the camera without its ROI; the ROI drops a band no foot of it
    stands in and narrows the columns (``fit_to_roi``): it decides whose feet are tiled,
    never where their heads may be, so an object standing in the ROI measures the same
    with or without it.
    Cached: ``geometry`` is the profile's compiled geometry, the same object for every frame
    of a camera, so the band is computed once per camera, frame size and model.
    """
    scaled = geometry if (width, height) == geometry.image_size else geometry.scaled_to(
        width, height)
    reliable_px = reliable_frame_px(width, height, model_px)
    # The rows come from the camera without its ROI; the ROI only narrows them (band.py).
    free = scaled if scaled.roi is None else dataclasses.replace(scaled, roi=None)
    band = small_object_band(free, min_height_m=min_height_m, reliable_px=reliable_px)
    if max_height_m is not None:
        band = reach_heads(free, band, max_height_m=max_height_m)
    if dynamic:
        regions = grow_below(band, height, reliable_px)
    else:
        regions = fill_tile_rows(band, height, model_px)
    regions = fit_to_roi(scaled, regions, max_height_m=max_height_m or min_height_m)
    regions.setflags(write=False)  # shared by every frame of the camera
    return regions


def grow_below(
    regions: npt.NDArray[np.int64], height: int, reliable_px: float
) -> npt.NDArray[np.int64]:
    """Regions (K, 4) grown down by ``reliable_px``, clipped to the frame.

    Why: below the band every object of interest is at least ``reliable_px`` tall, so the
    whole-frame pass finds it, but just below the band only at one to two times the
    detector's reliable size, 32-64 model px, with coarse edges that cost height accuracy.
    Grown by ``reliable_px``, objects whose foot lies up to that far below the band are
    measured on native-resolution boxes. Measured on the KITTI dev split (default INT8
    model, clean cars): not grown 5.5 % MAE, grown by 39 px or more (to the frame's
    bottom there) 5.1 %; on the 1280x720 bench camera the growth costs 1280 x 96 input px.
    """
    out = regions.copy()
    out[:, 3] = np.minimum(height, out[:, 3] + math.ceil(reliable_px))
    return out


def fill_tile_rows(
    regions: npt.NDArray[np.int64], height: int, model_px: int, *, overlap: float = 0.25
) -> npt.NDArray[np.int64]:
    """Regions (K, 4) grown downwards to the height of the tile rows they need anyway: n
    rows of ``model_px`` tiles overlapping by ``overlap``; up only where the frame ends.

    Why: an object larger than the reliable size whose foot lies just below the band is cut
    by the band's edge and then measured on the whole-frame pass's box, which is shrunk
    about 3x. Measured on the KITTI dev split (clean cars and pedestrians, MAE of the
    height): the bare band 5.5 %, the band grown to full tile rows 5.0 %, as tiles. Down,
    not up: the near ground is below the band, the sky above it.
    """
    out = regions.copy()
    span = out[:, 3] - out[:, 1]
    step = model_px - round(model_px * overlap)
    rows = np.maximum(1, np.ceil((span - model_px) / step).astype(np.int64) + 1)
    want = np.maximum(np.minimum(height, model_px + (rows - 1) * step), span)
    top = np.minimum(out[:, 1], height - want)
    out[:, 1], out[:, 3] = top, top + want
    return out


#: Detector input pixels the zoom regions may add to a frame (at GUIDED_ZOOM); nearest rows
#: first. Guided mode then costs about 0.5 + 0.5 M px on a 1280x720 camera, under tiles
#: mode's 1.6 M and the default MOHE_MAX_WORK_MPX (4 M). Measured on `mohe eval scene`
#: (INT8, a loaded 2-core machine): 1 M px raised the time per frame about 2.7x for 3 of
#: 10 cups more, 0.5 M about 1.6x for 2 of 10; balls and the walker unchanged.
ZOOM_BUDGET_PX = 500_000


def typical_height_m(low_m: float, high_m: float) -> float:
    """The typical height of a class whose plausible heights are [low, high] metres: their
    geometric mean (the median of the log-normal the labels use)."""
    return math.sqrt(max(low_m, 0.01) * high_m)


@lru_cache(maxsize=64)
def zoom_regions(
    geometry: CameraGeometry,
    width: int,
    height: int,
    small_height_m: float,
    *,
    zoom: float,
    budget_px: int = ZOOM_BUDGET_PX,
) -> npt.NDArray[np.int64]:
    """(K, 4) int64 frame px to run at ``zoom`` for a width x height frame of this camera
    (K = 0 or 1): the rows where an object ``small_height_m`` tall is under the detector's
    reliable size at native resolution but reaches it at ``zoom`` (farther, it is too small
    either way; nearer, upscaling a well-sized object only blurs it), from the nearest
    (lowest) row up as far as ``budget_px`` of detector input (area times zoom²) allows.
    Cached like :func:`guided_regions`.
    """
    scaled = geometry if (width, height) == geometry.image_size else geometry.scaled_to(
        width, height)
    band = small_object_band(scaled, min_height_m=small_height_m,
                             reliable_px=float(RELIABLE_HEIGHT_PX))
    if not len(band):
        band.setflags(write=False)
        return band
    x0, y0, x1, y1 = (int(v) for v in band[0])
    hopeless = small_object_band(scaled, min_height_m=small_height_m,
                                 reliable_px=RELIABLE_HEIGHT_PX / zoom)
    if len(hopeless):  # feet above its lowest row stay small even zoomed; heads reach up
        y0 = max(y0, int(hopeless[0, 3]) - RELIABLE_HEIGHT_PX)
    rows = int(budget_px // max(1.0, (x1 - x0) * zoom * zoom))
    out = np.array([[x0, max(y0, y1 - rows), x1, y1]], np.int64)
    if rows <= 0:
        out = out[:0]
    out.setflags(write=False)
    return out

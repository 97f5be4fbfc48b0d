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

from app.detection.detector import RELIABLE_HEIGHT_PX, stride_padded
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


#: Detector input pixels the zoom regions may add to a frame, nearest rows first; never
#: more than MOHE_MAX_WORK_MPX leaves beside the band and the whole-frame pass
#: (`app.pipeline.plan.camera_zoom_regions`).
ZOOM_BUDGET_PX = 4_000_000
#: The zoom factors guided mode runs rows at (model px per frame px), least first: each
#: row at the least one that brings the smallest named class to the detector's reliable
#: size. Measured on `mohe eval scene` (INT8): 2x finds 0.4 m chairs 10-15 m away that
#: native resolution misses (chairs 7/20 -> 16/20); adding 3x for the farthest rows found
#: no more (15/20) and made the knee-high person-like figures of the walker scene
#: "bottles" (fire hydrant 0.56 / bottle 0.52) and a walker's helmet a "chair".
ZOOM_FACTORS: tuple[int, ...] = (2,)
#: Rows past the largest factor's reach keep it while an object twice the class's typical
#: height still reaches the reliable size there: a 0.2 m cup is 1.7x the typical cup.
ZOOM_REACH = 2.0
#: A native-resolution zoom region this much inside the guided band's rows is left out:
#: the band runs those rows natively already.
NATIVE_INSIDE_BAND = 0.75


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
    model_px: int,
    max_height_m: float | None = None,
    factors: tuple[int, ...] = ZOOM_FACTORS,
    budget_px: int = ZOOM_BUDGET_PX,
    band_rows: tuple[int, int] | None = None,
    stride: int = 32,
) -> npt.NDArray[np.int64]:
    """(Z, 5) int64 rows to run upscaled for a width x height frame of this camera: x0 y0
    x1 y1 frame px and the zoom factor, nearest rows first.

    Each foot row gets the least zoom (1 = native resolution, then ``factors``) at which an
    object ``small_height_m`` tall standing there reaches the detector's reliable size:
    none where the whole-frame pass (the long side at ``model_px``) already sees it that
    large, the largest factor also where only an object ZOOM_REACH times as tall reaches it
    (farther, nothing of the class is found). One region per zoom holds those feet and the
    heads of what needs that zoom standing on them (objects under the reliable size at the
    zoom below, ZOOM_REACH times it where upscaled), its columns narrowed to the objects
    up to ``max_height_m`` (the tallest typical named class; None: ``small_height_m``)
    standing in the ROI. A native region NATIVE_INSIDE_BAND inside ``band_rows`` (the
    guided band's rows, which run natively anyway) is left out.
    Regions are taken nearest (lowest) first while their detector input (each side times
    the zoom, padded to the model's ``stride``) fits ``budget_px``; the one that does not
    fit is cut from the top (its farthest rows). Cached like :func:`guided_regions`.
    """
    scaled = geometry if (width, height) == geometry.image_size else geometry.scaled_to(
        width, height)
    free = scaled if scaled.roi is None else dataclasses.replace(scaled, roi=None)
    reach_m = max_height_m or small_height_m
    levels = (1, *factors)
    reliable = [reliable_frame_px(width, height, model_px)]
    reliable += [RELIABLE_HEIGHT_PX / z for z in levels]
    reliable[-1] = RELIABLE_HEIGHT_PX / (levels[-1] * ZOOM_REACH)
    # Lowest foot row where the object is under each size (frame px), -1: nowhere.
    bands = [small_object_band(free, min_height_m=small_height_m, reliable_px=r)
             for r in reliable]
    bottoms = [int(b[0, 3]) if len(b) else -1 for b in bands]
    rows: list[list[int]] = []
    left = budget_px
    for k, zoom in enumerate(levels):
        lower, upper = bottoms[k], bottoms[k + 1]  # feet in (upper, lower]
        if lower <= upper or lower < 0 or left <= 0:
            continue
        x0, top, x1 = (int(v) for v in bands[k][0, :3])
        # Heads of what needs this zoom: objects under the reliable size at the zoom
        # below, ZOOM_REACH times it where upscaled (a chair on the cups' rows is taller
        # than a cup).
        head_px = reliable[k] * (ZOOM_REACH if zoom > 1 else 1.0)
        if upper >= 0:
            top = max(top, math.floor(upper - head_px))
        region = np.array([[x0, max(0, top), x1, lower]], np.int64)
        region = fit_to_roi(scaled, region, max_height_m=reach_m)
        if not len(region):
            continue
        x0, y0, x1, y1 = (int(v) for v in region[0])
        if zoom == 1 and band_rows is not None:
            inside = min(y1, band_rows[1]) - max(y0, band_rows[0])
            if inside >= NATIVE_INSIDE_BAND * (y1 - y0):
                continue
        wide = stride_padded(x1 - x0, zoom, stride)
        fit = (int(left // wide) // stride * stride) // zoom  # frame rows that fit
        if fit < RELIABLE_HEIGHT_PX:
            break
        y0 = max(y0, y1 - fit)
        left -= wide * stride_padded(y1 - y0, zoom, stride)
        rows.append([x0, y0, x1, y1, zoom])
    out = np.array(rows, np.int64).reshape(-1, 5)
    out.setflags(write=False)
    return out

"""Where on the image an object of the smallest class of interest is too small to detect.

A calibrated camera knows how far away each ground pixel is, so it knows how tall an object
standing there appears. The detector's whole-frame pass sees the frame shrunk to its input
size, where objects under some ``reliable_px`` frame pixels are missed; only they need
high-resolution tiles. This module finds the foot positions where an object of
``min_height_m`` would be under ``reliable_px`` tall and returns the rectangle that holds
such objects whole:

    for a foot (u, v) on the ground ahead and inside the ROI:
        H_T(u, v) = HE-Net height of a box T = reliable_px tall standing at (u, v)
        small(u, v) = H_T(u, v) > min_height_m          (the object is under T px there)
    band = bounding box of [u - w_T, u + w_T] x [v - T, v] over the small feet

with w_T = ``width_ratio`` · T / 2 the half-width of an object as wide as ``width_ratio``
times its height. Feet above the horizon, behind the camera or outside the ROI are never
small: nothing of the sky or outside the ROI is tiled (an object whose foot is inside the
ROI still keeps its upper part, which may reach above the horizon by less than T).

The ROI decides whose feet count, not where heads may be. The rows of the band are the
ROI-free camera's (`small_object_band` on the geometry without its ROI), raised by
`reach_heads` until the tallest plausible object standing on any foot of the band keeps its
head inside; `fit_to_roi` then drops a band no foot of the ROI stands in and narrows its
columns to the objects standing in the ROI. So an ROI never moves a band edge through the
body of an object standing inside it: its box, and so its height, stays what it is without
the ROI. (Rows taken from the ROI's feet alone would put the top of the band of an ROI
starting below the horizon through the heads of people standing well inside it: their
native box is cut, and the coarser whole-frame box is measured, beside a ``duplicate``
torso.)

Pure geometry: numpy in, numpy out; the detector that runs the band knows nothing of it.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from app.core.types import F64, I64
from app.geometry.camera import CameraGeometry
from app.geometry.henet import estimate_heights_from_points

#: Foot positions are sampled on a grid this many frame px apart (rows and columns).
SAMPLE_STEP_PX = 8
#: Foot samples along a frame's long side at most: a frame over 1920 px long (a 50 MP
#: upload, say) is sampled with a step grown in proportion, so planning it costs what a
#: 1920-px frame's plan does (the band of a 9424x5301 frame took 15 s on the finer grid).
MAX_GRID_SIDE = 1920 // SAMPLE_STEP_PX


def grid_step(image_size: tuple[int, int], step_px: int) -> int:
    """The foot grid's step for a frame of ``image_size``: ``step_px``, or coarser so that
    the long side has at most MAX_GRID_SIDE samples."""
    return max(step_px, math.ceil(max(image_size) / MAX_GRID_SIDE))
#: Objects up to this many times as wide as tall fit the band sideways: a car side-on.
WIDTH_RATIO = 3.0


def small_object_band(
    geometry: CameraGeometry,
    *,
    min_height_m: float,
    reliable_px: float,
    step_px: int = SAMPLE_STEP_PX,
    width_ratio: float = WIDTH_RATIO,
) -> I64:
    """The rectangle of the frame where objects of ``min_height_m`` are under ``reliable_px``.

    geometry: the camera at the frame's resolution (``image_size`` = the frame's size).
    min_height_m: height of the smallest object of interest, metres (> 0).
    reliable_px: the smallest object height the detector's whole-frame pass finds reliably,
        in frame px (> 0).
    Returns (K, 4) int64 x0 y0 x1 y1 frame px, clipped to the frame, K = 0 (no small objects
    anywhere: every one is large enough for the whole-frame pass) or 1.
    """
    if not (math.isfinite(min_height_m) and min_height_m > 0):
        raise ValueError(f"min_height_m must be a positive number of metres, got {min_height_m}")
    if not (math.isfinite(reliable_px) and reliable_px > 0):
        raise ValueError(f"reliable_px must be a positive number of pixels, got {reliable_px}")
    step_px = grid_step(geometry.image_size, step_px)
    feet = _foot_grid(geometry.image_size, step_px)
    small = feet[small_feet(geometry, feet, min_height_m=min_height_m, reliable_px=reliable_px)]
    if len(small) == 0:
        return np.zeros((0, 4), np.int64)
    width, height = geometry.image_size
    half_w = 0.5 * width_ratio * reliable_px
    # A sample stands for the step x step cell around it: widen by one step each way.
    x0 = small[:, 0].min() - half_w - step_px
    x1 = small[:, 0].max() + half_w + step_px
    y0 = small[:, 1].min() - reliable_px - step_px
    y1 = small[:, 1].max() + step_px
    box = np.array(
        [[max(0.0, math.floor(x0)), max(0.0, math.floor(y0)),
          min(float(width), math.ceil(x1)), min(float(height), math.ceil(y1))]]
    )
    return box.astype(np.int64)


def reach_heads(
    geometry: CameraGeometry,
    regions: npt.ArrayLike,
    *,
    max_height_m: float,
    step_px: int = SAMPLE_STEP_PX,
) -> I64:
    """Regions (K, 4) x0 y0 x1 y1 frame px with each top raised so that an object
    ``max_height_m`` tall standing on any ground foot inside the region (and inside the
    ROI) has its head inside the region; clipped to the frame's top.

    Feet are sampled ``step_px`` apart as in `small_object_band`; where no height is
    measurable (above the horizon, behind the camera, outside the ROI) no object stands.
    """
    if not (math.isfinite(max_height_m) and max_height_m > 0):
        raise ValueError(f"max_height_m must be a positive number of metres, got {max_height_m}")
    out = np.asarray(regions, dtype=np.int64).reshape(-1, 4).copy()
    if len(out) == 0:
        return out
    step_px = grid_step(geometry.image_size, step_px)
    feet = _feet_within(_foot_grid(geometry.image_size, step_px), out)
    if len(feet) == 0:
        return out
    head_v = _head_rows(geometry, feet, max_height_m)
    standing = np.isfinite(head_v)
    u, v = feet[:, 0], feet[:, 1]
    # (K, N) feet inside each region; the highest head among them is the region's top.
    inside = (
        (u[None] >= out[:, 0:1]) & (u[None] <= out[:, 2:3])
        & (v[None] >= out[:, 1:2]) & (v[None] <= out[:, 3:4]) & standing[None]
    )
    top = np.where(inside, head_v[None], np.inf).min(axis=1)
    reached = np.isfinite(top)
    out[reached, 1] = np.minimum(out[reached, 1], np.maximum(0, np.floor(top[reached] - step_px)))
    return out


def fit_to_roi(
    geometry: CameraGeometry,
    regions: npt.ArrayLike,
    *,
    max_height_m: float,
    width_ratio: float = WIDTH_RATIO,
    step_px: int = SAMPLE_STEP_PX,
) -> I64:
    """Regions (K, 4) frame px narrowed to what objects standing in the camera's ROI need.

    A region keeps its rows. Its columns shrink to the feet inside it that stand in the ROI
    (on the ground ahead), each widened by half the width of an object ``max_height_m``
    tall standing there and ``width_ratio`` times as wide as tall; a region holding no
    such foot is dropped. Without an ROI the regions come back unchanged.
    Returns (K', 4) int64, K' ≤ K.
    """
    out = np.asarray(regions, dtype=np.int64).reshape(-1, 4).copy()
    if geometry.roi is None or len(out) == 0:
        return out
    if not (math.isfinite(max_height_m) and max_height_m > 0):
        raise ValueError(f"max_height_m must be a positive number of metres, got {max_height_m}")
    step_px = grid_step(geometry.image_size, step_px)
    feet = _feet_within(_foot_grid(geometry.image_size, step_px), out)
    if len(feet) == 0:
        return np.zeros((0, 4), np.int64)
    head_v = _head_rows(geometry, feet, max_height_m)  # NaN outside the ROI
    standing = np.isfinite(head_v)
    feet, head_v = feet[standing], head_v[standing]
    if len(feet) == 0:
        return np.zeros((0, 4), np.int64)
    u, v = feet[:, 0], feet[:, 1]
    half_w = 0.5 * width_ratio * (v - head_v) + step_px
    inside = (
        (u[None] >= out[:, 0:1]) & (u[None] <= out[:, 2:3])
        & (v[None] >= out[:, 1:2]) & (v[None] <= out[:, 3:4])
    )
    keep = inside.any(axis=1)
    left = np.where(inside, (u - half_w)[None], np.inf).min(axis=1)
    right = np.where(inside, (u + half_w)[None], -np.inf).max(axis=1)
    out[keep, 0] = np.maximum(out[keep, 0], np.floor(left[keep]))
    out[keep, 2] = np.minimum(out[keep, 2], np.ceil(right[keep]))
    return out[keep]


def _feet_within(feet: F64, regions: I64) -> F64:
    """The feet (N, 2) px inside the bounding box of all regions (K, 4), K ≥ 1."""
    lo, hi = regions[:, :2].min(axis=0), regions[:, 2:].max(axis=0)
    inside = ((feet >= lo) & (feet <= hi)).all(axis=1)
    within: F64 = feet[inside]
    return within


def _head_rows(geometry: CameraGeometry, feet_px: F64, height_m: float) -> F64:
    """(N,) image row of the head of an object ``height_m`` tall standing upright at each
    foot (N, 2) px, by bisection on its box height (a head above the frame reads 0; NaN
    where no object stands: above the horizon, behind the camera, outside the ROI)."""
    n = len(feet_px)
    lo = np.zeros(n)
    hi = feet_px[:, 1].copy()  # the head at the frame's top row

    def height_at(box_px: F64) -> F64:
        heads = feet_px - np.column_stack([np.zeros(n), box_px])
        return estimate_heights_from_points(feet_px, heads, geometry, sigma_px=0.0).height_m

    standing = np.isfinite(height_at(np.full(n, 1.0)))
    # A head that would lie above the frame: the whole column up to row 0.
    short = height_at(hi) < height_m
    for _ in range(12):  # hi - lo under a quarter pixel for frames up to 1000 rows
        mid = 0.5 * (lo + hi)
        # NaN (the head ray past where heights are defined) counts as too tall.
        tall = ~(height_at(mid) < height_m)
        hi = np.where(tall, mid, hi)
        lo = np.where(tall, lo, mid)
    rows = np.where(short, 0.0, feet_px[:, 1] - hi)
    return np.where(standing, rows, np.nan)


def small_feet(
    geometry: CameraGeometry, feet_px: F64, *, min_height_m: float, reliable_px: float
) -> npt.NDArray[np.bool_]:
    """(N,) whether an object ``min_height_m`` tall standing at each foot (N, 2) original px
    is shorter than ``reliable_px`` in the image (False where no height is measurable there:
    above the horizon, behind the camera, outside the ROI)."""
    heads = feet_px - np.array([0.0, reliable_px])
    tall_at_t = estimate_heights_from_points(feet_px, heads, geometry, sigma_px=0.0).height_m
    # NaN (not measurable) compares False, as it should.
    result: npt.NDArray[np.bool_] = tall_at_t > min_height_m
    return result


def _foot_grid(image_size: tuple[int, int], step_px: int) -> F64:
    """(N, 2) pixel centres every ``step_px`` over the frame, the last row and column included."""
    width, height = image_size
    us = np.unique(np.append(np.arange(0, width, step_px), width - 1)).astype(np.float64)
    vs = np.unique(np.append(np.arange(0, height, step_px), height - 1)).astype(np.float64)
    u, v = np.meshgrid(us, vs)
    return np.column_stack([u.ravel(), v.ravel()])

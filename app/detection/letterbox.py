"""Where a frame region lands in a model input, and the exact way back.

Boxes use edge coordinates (pixel i covers [i, i+1)), in which ``cv2.resize`` is a pure scale:
a region resized from w to w' px maps x to x·w'/w. Un-mapping therefore divides by the scale
actually used (the rounded size over the original), not by the nominal ratio.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from app.core.types import F32, U8

PAD_VALUE = 114  # Ultralytics' letterbox grey; also a neutral value after NanoDet's mean/std
#: How a region is shrunk: "fast" averages exact 2 x 2 halvings first (OpenCV's integer fast
#: path) and resamples the rest with INTER_AREA; "area" is one INTER_AREA resize. Both are box
#: filters and pure scales in edge coordinates. The service uses "fast"; the INT8 calibration
#: recipe is pinned to "area" (app.models.quantize).
SHRINKS = ("fast", "area")


@dataclass(frozen=True)
class Placement:
    """``input_px = (frame_px - origin_px) * scale + pad_px`` per axis (x, then y).

    origin_px: top-left of the frame region used (0, 0 for the whole frame; a tile's corner).
    scale: input px per frame px along x and y.
    pad_px: where the region's top-left lands in the model input.
    """

    origin_px: tuple[float, float]
    scale: tuple[float, float]
    pad_px: tuple[float, float]


def boxes_to_frame(
    xyxy: F32, placements: Sequence[Placement], batch: npt.NDArray[np.int64]
) -> F32:
    """Model-input boxes (N, 4) px -> frame boxes (N, 4) px, box k through
    ``placements[batch[k]]`` (the inverse of each placement, vectorised over boxes)."""
    origin = np.array([p.origin_px * 2 for p in placements], np.float32).reshape(-1, 4)
    scale = np.array([p.scale * 2 for p in placements], np.float32).reshape(-1, 4)
    pad = np.array([p.pad_px * 2 for p in placements], np.float32).reshape(-1, 4)
    out: F32 = ((xyxy - pad[batch]) / scale[batch] + origin[batch]).astype(np.float32)
    return out


def fit_size(
    w: int, h: int, canvas_w: int, canvas_h: int, *, max_scale: float | None = None
) -> tuple[int, int]:
    """(width, height) px a w x h region takes letterboxed into a canvas_w x canvas_h
    canvas: one scale for both axes, never above ``max_scale``, each side rounded."""
    r = min(canvas_w / w, canvas_h / h)
    if max_scale is not None:
        r = min(r, max_scale)
    return max(1, round(w * r)), max(1, round(h * r))


def place(
    region: U8,
    canvas: U8,
    *,
    keep_ratio: bool = True,
    center: bool = True,
    max_scale: float | None = None,
    origin_px: tuple[float, float] = (0.0, 0.0),
    shrink: str = "fast",
) -> Placement:
    """Resize ``region`` (h, w, 3) into ``canvas`` (H, W, 3) in place; returns its Placement.

    keep_ratio: letterbox (one scale, padding) instead of stretching to the canvas.
    center: pad equally on both sides (Ultralytics) instead of right/bottom only.
    max_scale: never enlarge beyond this (1.0 keeps native pixels for tiles and native mode).
    shrink: one of SHRINKS, how a region larger than its target is resampled.
    The canvas outside the placed region is filled with PAD_VALUE.
    """
    h, w = region.shape[:2]
    H, W = canvas.shape[:2]
    new_w, new_h = fit_size(w, h, W, H, max_scale=max_scale) if keep_ratio else (W, H)
    pad_x = (W - new_w) // 2 if center else 0
    pad_y = (H - new_h) // 2 if center else 0
    canvas[...] = PAD_VALUE
    target = canvas[pad_y : pad_y + new_h, pad_x : pad_x + new_w]
    if (new_w, new_h) == (w, h):
        target[...] = region
    else:
        # INTER_AREA when shrinking avoids aliasing small objects away; LINEAR when enlarging.
        interp = cv2.INTER_AREA if new_w < w else cv2.INTER_LINEAR
        source = _halve_for(region, new_w, new_h) if shrink == "fast" else region
        cv2.resize(source, (new_w, new_h), dst=target, interpolation=interp)
    return Placement(origin_px, (new_w / w, new_h / h), (float(pad_x), float(pad_y)))


def _halve_for(region: U8, new_w: int, new_h: int) -> U8:
    """``region`` averaged over 2 x 2 pixels while it stays at least twice the target size.

    Why: OpenCV's INTER_AREA at a non-integer ratio costs about 5 ms for 1280x720 -> 416x234
    on two cores; one exact halving first (its integer fast path), then the remaining ratio,
    about 2.5 ms. Both steps are box filters and pure scales in edge coordinates, so the
    Placement of the whole resize stays new/old size per axis.
    """
    h, w = region.shape[:2]
    while w % 2 == 0 and h % 2 == 0 and w >= 2 * new_w and h >= 2 * new_h:
        region = np.asarray(
            cv2.resize(region, (w // 2, h // 2), interpolation=cv2.INTER_AREA), np.uint8)
        h, w = region.shape[:2]
    return region

"""Box overlap measures, the one copy used by NMS, tile merging, tracking and evaluation.

Boxes are (N, 4) x1 y1 x2 y2 in pixels; float32 input stays float32 (the detector's hot
path), anything else is computed in float64.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

Boxes = npt.NDArray[np.floating]


def _boxes(xyxy: npt.ArrayLike) -> Boxes:
    b = np.asarray(xyxy)
    if b.dtype != np.float32:
        b = b.astype(np.float64)
    return b.reshape(-1, 4)


def box_area(xyxy: npt.ArrayLike) -> Boxes:
    """(N,) areas px² of boxes (N, 4); inverted or degenerate boxes have area 0."""
    b = _boxes(xyxy)
    area: Boxes = np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)
    return area


def box_intersection(a_xyxy: npt.ArrayLike, b_xyxy: npt.ArrayLike) -> Boxes:
    """(N, M) intersection areas px² of every box of a (N, 4) with every box of b (M, 4)."""
    a, b = _boxes(a_xyxy), _boxes(b_xyxy)
    w = np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0])
    h = np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1])
    inter: Boxes = np.clip(w, 0, None) * np.clip(h, 0, None)
    return inter


def box_iou(a_xyxy: npt.ArrayLike, b_xyxy: npt.ArrayLike) -> Boxes:
    """(N, M) intersection over union of boxes a (N, 4) and b (M, 4); 0 where both are
    empty."""
    inter = box_intersection(a_xyxy, b_xyxy)
    union = box_area(a_xyxy)[:, None] + box_area(b_xyxy)[None, :] - inter
    iou: Boxes = inter / np.maximum(union, 1e-9)
    return iou

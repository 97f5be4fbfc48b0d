"""Class-aware non-maximum suppression and the box overlap measures it and tile merging use."""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float32]
IndexArray = npt.NDArray[np.int64]


def pairwise_intersection(a: FloatArray, b: FloatArray) -> FloatArray:
    """Intersection areas (N, M) px² of boxes a (N, 4) and b (M, 4), xyxy px."""
    w = np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0])
    h = np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1])
    inter: FloatArray = np.clip(w, 0, None) * np.clip(h, 0, None)
    return inter


def box_area(xyxy: FloatArray) -> FloatArray:
    """Areas (N,) px² of boxes (N, 4) xyxy px; zero for degenerate boxes."""
    area: FloatArray = np.clip(xyxy[:, 2] - xyxy[:, 0], 0, None) * np.clip(
        xyxy[:, 3] - xyxy[:, 1], 0, None
    )
    return area


def pairwise_iou(a: FloatArray, b: FloatArray) -> FloatArray:
    """Intersection over union (N, M) of boxes a (N, 4) and b (M, 4), xyxy px."""
    inter = pairwise_intersection(a, b)
    union = box_area(a)[:, None] + box_area(b)[None, :] - inter
    iou: FloatArray = inter / np.maximum(union, 1e-9)
    return iou


def nms(
    xyxy: FloatArray,
    score: FloatArray,
    class_id: IndexArray,
    *,
    iou: float = 0.45,
    max_det: int = 300,
) -> IndexArray:
    """Greedy class-aware NMS; returns indices (K,) of the kept boxes, best score first.

    xyxy (N, 4) px, score (N,), class_id (N,); boxes of different classes never suppress each
    other. Runs OpenCV's C++ ``NMSBoxesBatched``: measured here 0.07 ms for 100 candidates
    against 2.9 ms for a numpy loop over kept boxes (34 vs 23 ms at 3000, a count the
    confidence threshold never leaves).
    """
    if len(score) == 0:
        return np.zeros((0,), np.int64)
    xywh = np.empty((len(score), 4), np.float64)
    xywh[:, :2] = xyxy[:, :2]
    xywh[:, 2:] = xyxy[:, 2:] - xyxy[:, :2]
    keep = cv2.dnn.NMSBoxesBatched(
        xywh,  # type: ignore[arg-type]  # the stubs say Sequence, the binding takes arrays
        score.astype(np.float32),  # type: ignore[arg-type]
        class_id.astype(np.int32),  # type: ignore[arg-type]
        0.0,
        float(iou),
    )
    return np.asarray(keep, np.int64).reshape(-1)[:max_det]

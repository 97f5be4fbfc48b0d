"""Box association primitives shared by the tracker and the evaluation's label matching."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]


def box_area(xyxy: npt.ArrayLike) -> F64:
    """(N,) area of boxes (N, 4) x1 y1 x2 y2 in px²; inverted boxes have area 0."""
    b = np.asarray(xyxy, dtype=np.float64).reshape(-1, 4)
    return np.asarray(
        np.clip(b[:, 2] - b[:, 0], 0.0, None) * np.clip(b[:, 3] - b[:, 1], 0.0, None),
        dtype=np.float64,
    )


def box_intersection(a_xyxy: npt.ArrayLike, b_xyxy: npt.ArrayLike) -> F64:
    """(N, M) intersection area in px² of every box in a (N, 4) with every box in b (M, 4)."""
    a = np.asarray(a_xyxy, dtype=np.float64).reshape(-1, 1, 4)
    b = np.asarray(b_xyxy, dtype=np.float64).reshape(1, -1, 4)
    w = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0.0, None)
    h = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0.0, None)
    return np.asarray(w * h, dtype=np.float64)


def box_iou(a_xyxy: npt.ArrayLike, b_xyxy: npt.ArrayLike) -> F64:
    """(N, M) intersection over union of boxes a (N, 4) and b (M, 4); 0 where both are empty."""
    inter = box_intersection(a_xyxy, b_xyxy)
    union = box_area(a_xyxy)[:, None] + box_area(b_xyxy)[None, :] - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = np.where(union > 0, inter / union, 0.0)
    return np.asarray(iou, dtype=np.float64)


def greedy_match(score: F64, threshold: float) -> tuple[I64, I64]:
    """One-to-one pairs (row, col) taken best score first, each score ≥ ``threshold``.

    score: (N, M); entries set to -inf (or below the threshold) are never paired.
    Returns two (K,) int64 arrays of row and column indices, best pairs first. Greedy is
    what the detection benchmarks (PASCAL, KITTI, COCO) use and, at IoU ≥ 0.5, gives the
    same pairs as an optimal assignment whenever boxes of one class rarely overlap.
    """
    score = np.asarray(score, dtype=np.float64)
    rows, cols = np.nonzero(score >= threshold)
    order = np.argsort(-score[rows, cols], kind="stable")
    used_rows = np.zeros(score.shape[0], dtype=np.bool_)
    used_cols = np.zeros(score.shape[1], dtype=np.bool_)
    pairs: list[tuple[int, int]] = []
    # The loop runs over candidate pairs above the threshold, a handful per box.
    for r, c in zip(rows[order].tolist(), cols[order].tolist(), strict=True):
        if not used_rows[r] and not used_cols[c]:
            used_rows[r] = used_cols[c] = True
            pairs.append((r, c))
    if not pairs:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    matched = np.array(pairs, dtype=np.int64)
    return matched[:, 0].copy(), matched[:, 1].copy()

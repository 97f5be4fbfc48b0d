"""Box association primitives shared by the tracker and the evaluation's label matching."""

from __future__ import annotations

import numpy as np

from app.core.types import F64, I64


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

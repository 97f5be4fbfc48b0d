"""Vectorised IoU and greedy one-to-one matching."""

from __future__ import annotations

import numpy as np
import pytest

from app.detection.boxes import box_iou
from app.tracking.association import greedy_match


def test_iou_matrix_values_and_shape() -> None:
    a = [[0, 0, 10, 10], [0, 0, 0, 0]]
    b = [[5, 0, 15, 10], [0, 0, 10, 10], [20, 20, 30, 30]]
    iou = box_iou(a, b)
    assert iou.shape == (2, 3)
    np.testing.assert_allclose(iou[0], [50 / 150, 1.0, 0.0])
    np.testing.assert_array_equal(iou[1], 0.0)  # an empty box overlaps nothing, no NaN


@pytest.mark.parametrize(("n", "m"), [(0, 0), (0, 3), (3, 0)])
def test_empty_shapes(n: int, m: int) -> None:
    assert box_iou(np.zeros((n, 4)), np.zeros((m, 4))).shape == (n, m)
    rows, cols = greedy_match(np.zeros((n, m)), 0.5)
    assert rows.size == cols.size == 0


def test_greedy_takes_best_first_and_respects_threshold() -> None:
    score = np.array([[0.9, 0.8], [0.85, 0.4]])
    rows, cols = greedy_match(score, 0.5)
    # (0,0) first; row 1 may then only take column 1, whose 0.4 is below the threshold.
    assert list(zip(rows.tolist(), cols.tolist(), strict=True)) == [(0, 0)]
    rows, cols = greedy_match(score, 0.3)
    assert sorted(zip(rows.tolist(), cols.tolist(), strict=True)) == [(0, 0), (1, 1)]

"""Weighted median and σ-weighted Huber location over NaN-padded track rows."""

from __future__ import annotations

import numpy as np
import pytest

from app.tracking.robust import huber_location, weighted_median

NAN = float("nan")


def test_weighted_median_hand_computed() -> None:
    values = np.array([[3.0, 1.0, 2.0, NAN], [1.0, 2.0, 3.0, 4.0], [NAN, NAN, NAN, NAN]])
    weights = np.array([[1.0, 1.0, 1.0, 9.0], [1.0, 1.0, 1.0, 5.0], [1.0, 1.0, 1.0, 1.0]])
    out = weighted_median(values, weights)
    # Row 0: the NaN's weight does not count -> plain median 2; row 1: 4 holds 5/8.
    assert out[:2] == pytest.approx([2.0, 4.0])
    assert np.isnan(out[2])


def test_huber_equals_the_weighted_mean_without_outliers() -> None:
    values = np.array([[1.50, 1.52, 1.49, NAN]])
    sigma = np.array([[0.05, 0.10, 0.05, 1.0]])
    w = 1.0 / np.array([0.05, 0.10, 0.05]) ** 2
    expected = np.sum(w * values[0, :3]) / np.sum(w)
    assert huber_location(values, sigma)[0] == pytest.approx(expected, abs=1e-9)


def test_huber_bounds_an_outlier_and_skips_empty_rows() -> None:
    values = np.array([[1.5, 1.5, 1.5, 9.0], [NAN, NAN, NAN, NAN]])
    sigma = np.full((2, 4), 0.1)
    out = huber_location(values, sigma)
    # A value 75σ away pulls with weight k/75 of the others': the estimate moves ~1.5σ·(1/3)
    # at most, never towards the 1/σ² mean of 3.125.
    assert 1.5 < out[0] < 1.5 + 0.1
    assert np.isnan(out[1])
    assert huber_location(np.zeros((0, 4)), np.zeros((0, 4))).shape == (0,)

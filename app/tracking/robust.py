"""Robust per-track height: a σ-weighted Huber location over each track's measured heights.

Rows are tracks, columns a track's measurements (padded with NaN), so one call serves every
track that was seen in a frame. Each measurement i carries its own standard deviation σᵢ;
the estimate minimises Σ ρ((hᵢ − m)/σᵢ) with Huber's ρ, i.e. a weighted mean with weights
1/σᵢ² for measurements within ``k``·σᵢ of the estimate and a bounded pull (weight
k/(σᵢ·|hᵢ − m|)) beyond, so that one cut-off or merged box cannot drag a track far.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from app.core.types import F64

# Huber's threshold in standard deviations (Huber 1964; 1.345 gives 95% efficiency on
# Gaussian noise, 1.5 is the common rounder choice with nearly the same efficiency).
HUBER_K = 1.5
# Reweighting passes after the weighted-median start; the estimate moves < 0.1 mm after a
# handful on the track histories measured (KITTI tracking 0001).
HUBER_ITERATIONS = 8


def weighted_median(values: npt.ArrayLike, weights: npt.ArrayLike) -> F64:
    """(K,) weighted median of each row of values (K, L); NaN entries are skipped.

    weights (K, L) ≥ 0. The lower weighted median: the smallest value whose cumulative
    weight reaches half the row's total. NaN for a row without a finite value.
    """
    x = np.asarray(values, dtype=np.float64)
    w = np.where(np.isfinite(x), np.asarray(weights, dtype=np.float64), 0.0)
    order = np.argsort(np.where(np.isfinite(x), x, np.inf), axis=1)
    x_sorted = np.take_along_axis(x, order, axis=1)
    cumulative = np.cumsum(np.take_along_axis(w, order, axis=1), axis=1)
    total = cumulative[:, -1:] if x.shape[1] else np.zeros((x.shape[0], 1))
    pick = np.argmax(cumulative >= 0.5 * total, axis=1)
    out = x_sorted[np.arange(x.shape[0]), pick] if x.shape[1] else np.full(x.shape[0], np.nan)
    return np.asarray(np.where(total[:, 0] > 0.0, out, np.nan), dtype=np.float64)


def huber_location(values: npt.ArrayLike, sigma: npt.ArrayLike, *, k: float = HUBER_K) -> F64:
    """(K,) σ-weighted Huber estimate of each row of values (K, L) in the values' unit.

    sigma (K, L) > 0: each value's standard deviation (same unit). NaN values are skipped;
    NaN for a row without one. Starts at the 1/σ²-weighted median and reweights
    :data:`HUBER_ITERATIONS` times.
    """
    x = np.asarray(values, dtype=np.float64)
    s = np.asarray(sigma, dtype=np.float64)
    finite = np.isfinite(x) & np.isfinite(s) & (s > 0.0)
    x0 = np.where(finite, x, 0.0)
    s0 = np.where(finite, s, 1.0)
    w = np.where(finite, 1.0 / (s0 * s0), 0.0)
    m = weighted_median(np.where(finite, x, np.nan), w)
    has = np.isfinite(m)
    m = np.where(has, m, 0.0)
    for _ in range(HUBER_ITERATIONS):
        r = np.abs(x0 - m[:, None]) / s0
        # min(1, k/r) without dividing by zero where a value sits on the estimate.
        pull = k / np.maximum(r, k)
        ww = w * pull
        m = np.sum(ww * x0, axis=1) / np.where(has, np.sum(ww, axis=1), 1.0)
    return np.asarray(np.where(has, m, np.nan), dtype=np.float64)

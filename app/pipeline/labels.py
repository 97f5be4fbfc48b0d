"""Labels that agree with the size: the detector's class scores weighed by the metric height.

A detector sees a 20 cm bottle 10 m away as a 20 px blob and often calls it "person"; the
geometry then measures it at 0.2 m, a height no person has. The detector's runner-up
classes for the box (kept through NMS, :attr:`Detections.top_class_id`) usually include
the right one. Each box's label becomes the hypothesis of largest posterior

    p(c | box, h) ∝ s_c · L_c(h),   p(none | box, h) ∝ Π_k (1 − s_k) · L_none(h)

over its K best classes c with scores s_c and "none of these" (junk, a cone, a class the
detector did not rank), where L_c is a log-normal height likelihood from the class's
plausible range ``[low, high]`` (the profile's where it overrides one): median √(low·high),
log-σ ``ln(high/low) / (2·RANGE_LOG_SIGMAS)``, widened by the measurement's own relative
σ. "None of these", and a class absent from the ranges (a custom model's own), have a flat
likelihood over log-heights from FLAT_LOW_M to FLAT_HIGH_M.

A runner-up replaces the detector's label only with the evidence a detection of its own
needs: its class's range holds the height (within the plausibility screen's slack), its
score reaches the confidence threshold c0 the detector reports boxes at, it is at least
MIN_RUNNER_UP_RATIO of the detector's top score (a confident "person" measured 0.2 m is a
person whose foot is hidden, not a bottle), its posterior beats "none of these", and, where
the request names classes, it is a named one. A cup the detector calls "person" 0.29 with
"sports ball" 0.21 second is not turned into a measured ball, nor a knee-high cone into a
bottle (on KITTI a 0.81 m "person" post would otherwise become a 0.18 "fire hydrant"). A
box with no such class keeps the detector's label and is rejected by the screen as before.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.core.types import F64, I64
from app.pipeline.plausibility import RANGE_SIGMAS, PlausibilityRules

#: The plausible range spans this many log-σ either side of the median.
RANGE_LOG_SIGMAS = 2.0
#: Least score of a runner-up class for it to become the label (the service passes c0).
MIN_ALTERNATIVE_SCORE = 0.25
#: Least ratio of a runner-up's score to the detector's top score for it to become the label.
MIN_RUNNER_UP_RATIO = 0.5
#: Heights a class without a range spreads its (flat, in log-height) likelihood over.
FLAT_LOW_M = 0.05
FLAT_HIGH_M = 50.0
_LOG_SQRT_2PI = 0.5 * np.log(2.0 * np.pi)


@dataclass(frozen=True)
class SizeLabels:
    """Per box (N,): the chosen class id, the detector's own, and the chosen class's
    posterior share among the box's K classes ("none of these" only gates a relabel)."""

    class_id: I64
    detector_class_id: I64
    label_confidence: F64


def class_log_normals(rules: PlausibilityRules, class_names: Sequence[str]) -> tuple[F64, F64]:
    """(C,) log-median and (C,) log-σ of each class's height likelihood. A class without a
    range (flat likelihood) has log-σ NaN, a never-plausible one log-σ +inf (likelihood
    0); both have log-median NaN."""
    low, high = rules.bounds_for(class_names)
    unchecked = (low == 0.0) & np.isinf(high)
    never = low > high
    ranged = ~unchecked & ~never
    lo = np.where(ranged, np.maximum(low, 0.01), 1.0)
    hi = np.where(ranged, np.maximum(high, lo * 1.01), 2.0)
    mu = 0.5 * (np.log(lo) + np.log(hi))
    sd = (np.log(hi) - np.log(lo)) / (2.0 * RANGE_LOG_SIGMAS)
    mu = np.where(ranged, mu, np.nan)
    sd = np.where(unchecked, np.nan, np.where(never, np.inf, sd))
    return mu, sd


def size_labels(
    top_class_id: npt.ArrayLike,
    top_score: npt.ArrayLike,
    height_m: npt.ArrayLike,
    height_sigma_m: npt.ArrayLike,
    class_names: Sequence[str],
    rules: PlausibilityRules,
    allowed: npt.ArrayLike | None = None,
    min_score: npt.ArrayLike = MIN_ALTERNATIVE_SCORE,
) -> SizeLabels:
    """The max-posterior class of each box (see the module doc), vectorised over boxes.

    top_class_id, top_score: (N, K) the detector's best classes and scores, column 0 its
    label; height_m, height_sigma_m: (N,) the geometry's heights and σ, metres (NaN: no
    height, the detector's label stays); allowed: class ids a runner-up may take (None:
    any); min_score: the least score of a runner-up, one number or (C,) by class id.
    """
    ids = np.asarray(top_class_id, np.int64)
    scores = np.asarray(top_score, np.float64)
    n = ids.shape[0]
    h = np.asarray(height_m, np.float64).reshape(n)
    sigma = np.nan_to_num(np.asarray(height_sigma_m, np.float64).reshape(n), nan=0.0)
    own = ids[:, 0].copy() if ids.size else np.zeros(0, np.int64)
    if n == 0:
        return SizeLabels(own, own.copy(), np.zeros(0))
    mu, sd = class_log_normals(rules, class_names)
    low, high = rules.bounds_for(class_names)
    measured = np.isfinite(h) & (h > 0)
    safe_h = np.where(measured, h, 1.0)
    log_h = np.log(safe_h)[:, None]
    rel = (sigma / safe_h)[:, None]
    sd_k, mu_k = sd[ids], mu[ids]
    total = np.sqrt(np.where(np.isfinite(sd_k), sd_k, 0.0) ** 2 + rel ** 2)
    log_flat = -np.log(np.log(FLAT_HIGH_M / FLAT_LOW_M))
    with np.errstate(divide="ignore", invalid="ignore"):
        log_like = np.where(
            np.isnan(sd_k), log_flat,
            np.where(np.isinf(sd_k), -np.inf,
                     -0.5 * ((log_h - mu_k) / total) ** 2 - np.log(total) - _LOG_SQRT_2PI))
        log_post = np.log(np.maximum(scores, 1e-12)) + log_like
    # A class listed twice (tiles and a whole-frame pass) counts once.
    repeat = np.zeros(ids.shape, np.bool_)
    for k in range(1, ids.shape[1]):
        repeat[:, k] = (ids[:, :k] == ids[:, k : k + 1]).any(axis=1)
    log_none = np.where(repeat, 0.0, np.log1p(-np.clip(scores, 0.0, 1.0 - 1e-9))).sum(
        axis=1) + log_flat
    slack = RANGE_SIGMAS * sigma[:, None]
    fits = (h[:, None] + slack >= low[ids]) & (h[:, None] - slack <= high[ids])
    least = np.broadcast_to(np.asarray(min_score, np.float64), (len(class_names),))
    may = np.zeros(ids.shape, np.bool_)
    may[:, 0] = True
    may[:, 1:] = ((scores[:, 1:] >= least[ids[:, 1:]])
                  & (scores[:, 1:] >= MIN_RUNNER_UP_RATIO * scores[:, :1])
                  & (log_post[:, 1:] > log_none[:, None]) & ~repeat[:, 1:]
                  & (ids[:, 1:] != ids[:, :1]))
    if allowed is not None:
        may[:, 1:] &= np.isin(ids[:, 1:], np.asarray(allowed, np.int64))
    candidate = may & fits & measured[:, None] & np.isfinite(log_post)
    choice = np.argmax(np.where(candidate, log_post, -np.inf), axis=1)
    choice = np.where(candidate.any(axis=1), choice, 0)
    rows = np.arange(n)
    finite = np.where(np.isfinite(log_post), log_post, -np.inf)
    peak = finite.max(axis=1, keepdims=True)
    peak = np.where(np.isfinite(peak), peak, 0.0)
    weights = np.where(np.isfinite(finite), np.exp(finite - peak), 0.0)
    total_w = weights.sum(axis=1)
    share = np.where(total_w > 0, weights[rows, choice] / np.maximum(total_w, 1e-300), 0.0)
    by_score = scores[rows, choice] / np.maximum(scores.sum(axis=1), 1e-12)
    confidence = np.where(measured & (total_w > 0), share, by_score)
    return SizeLabels(ids[rows, choice], own, np.clip(confidence, 0.0, 1.0))

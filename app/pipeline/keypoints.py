"""People measured from their keypoints instead of their box edges.

A box's top is the highest thing the detector saw — a raised hand, an umbrella — and its
bottom the lowest foot. From MoveNet's keypoints (:mod:`app.detection.pose`):

* **foot**: the lowest confident ankle, lowered by the ankle-to-sole offset. Ankle height
  is 0.039 of stature (Drillis & Contini 1966), so the sole lies ``ANKLE_TO_SOLE`` = 0.039 /
  (0.936 − 0.039) of the ankle-to-eye span below the ankle;
* **head top**: the eyes and ears sit at 0.936 of stature, 0.064 below the vertex, so the
  top lies ``EYE_TO_VERTEX`` = 0.064 / (0.936 − 0.039) of the ankle-to-eye span above them
  (the nose, 0.03 lower, when no eye or ear is confident). The box top is kept when it lies
  within ``BOX_TOP_TOLERANCE`` of that span above the estimate — it is then the head's own
  edge, measured directly — and replaced by the estimate when it lies higher (arms, hats).

Boxes without a confident ankle and face keep their box foot and head. All of it is one
numpy expression over the N boxes. `MeasureService` runs it for the option people=keypoints
(/estimate, /stream, ``mohe estimate``, ``mohe eval``): `people_to_pose`, MoveNet on those
boxes, then `apply_keypoints`.
"""

from __future__ import annotations

import dataclasses
import time
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from app.core.types import F64, Mask

if TYPE_CHECKING:
    from app.pipeline.estimate import FrameResult
    from app.pipeline.plan import FrameOptions


NOSE, EYES, EARS, ANKLES = 0, (1, 2), (3, 4), (15, 16)
MIN_KEYPOINT_SCORE = 0.3
ANKLE_TO_SOLE = 0.039 / (0.936 - 0.039)
EYE_TO_VERTEX = 0.064 / (0.936 - 0.039)
NOSE_TO_VERTEX = 0.094 / (0.906 - 0.039)
BOX_TOP_TOLERANCE = 0.04


def foot_head_from_keypoints(
    box_xyxy: npt.ArrayLike, keypoints: npt.ArrayLike, min_score: float = MIN_KEYPOINT_SCORE
) -> tuple[F64, F64, Mask]:
    """Foot and head points of N people from their boxes (N, 4) px and keypoints
    (N, 17, 3) x px, y px, score. Returns foot_px (N, 2), head_px (N, 2) and (N,) bool,
    True where the keypoints were used (False: the box's bottom and top middle)."""
    boxes = np.asarray(box_xyxy, dtype=np.float64).reshape(-1, 4)
    kp = np.asarray(keypoints, dtype=np.float64).reshape(-1, 17, 3)
    x, y, ok = kp[..., 0], kp[..., 1], kp[..., 2] >= min_score
    # Lowest confident ankle (largest y).
    ankle_y = np.where(ok[:, ANKLES], y[:, ANKLES], -np.inf)
    lowest = np.argmax(ankle_y, axis=1)
    has_ankle = np.isfinite(ankle_y.max(axis=1))
    foot_ankle_y = np.take_along_axis(y[:, ANKLES], lowest[:, None], axis=1)[:, 0]
    foot_x = np.take_along_axis(x[:, ANKLES], lowest[:, None], axis=1)[:, 0]
    # Eyes and ears, else the nose.
    face = EYES + EARS
    face_ok = ok[:, face]
    n_face = face_ok.sum(axis=1)
    face_y = np.where(n_face > 0, (y[:, face] * face_ok).sum(axis=1) / np.maximum(n_face, 1),
                      y[:, NOSE])
    face_x = np.where(n_face > 0, (x[:, face] * face_ok).sum(axis=1) / np.maximum(n_face, 1),
                      x[:, NOSE])
    has_face = (n_face > 0) | ok[:, NOSE]
    ratio = np.where(n_face > 0, EYE_TO_VERTEX, NOSE_TO_VERTEX)
    span = foot_ankle_y - face_y
    used = has_ankle & has_face & (span > 0)
    top_estimate = face_y - ratio * span
    box_top = boxes[:, 1]
    head_y = np.where(box_top >= top_estimate - BOX_TOP_TOLERANCE * span, box_top, top_estimate)
    foot_y = foot_ankle_y + ANKLE_TO_SOLE * span

    box_x = 0.5 * (boxes[:, 0] + boxes[:, 2])
    foot = np.stack([np.where(used, foot_x, box_x), np.where(used, foot_y, boxes[:, 3])], axis=1)
    head = np.stack([np.where(used, face_x, box_x), np.where(used, head_y, box_top)], axis=1)
    return foot, head, np.asarray(used, np.bool_)


def people_to_pose(result: FrameResult) -> npt.NDArray[np.int64]:
    """(P,) rows of ``result`` that pose runs on: the plausible, measured people (so its
    cost stays bounded by the people in view, not by the boxes)."""
    objects = result.objects
    if not len(objects):
        return np.zeros(0, np.int64)
    labels = np.array(objects.labels, dtype=object)
    return np.flatnonzero((labels == "person") & result.plausible & np.isfinite(objects.height_m))


def apply_keypoints(
    result: FrameResult,
    options: FrameOptions,
    rows: npt.NDArray[np.int64],
    keypoints: npt.ArrayLike,
    *,
    pose_ms: float = 0.0,
) -> FrameResult:
    """Re-measure the people at ``rows`` (P,) of ``result`` from their keypoints (P, 17, 3)
    x px, y px, score, with the frame's settled ``options`` and the geometry ``result`` was
    measured with; the new heights go through the plausibility check again (unless
    ``options.include_implausible``). Sets ``keypoints_used`` (N,) and ``timings_ms["pose"]``:
    ``pose_ms`` (the crops and session runs) plus this step, ms."""
    from app.geometry.henet import estimate_heights_from_points
    from app.pipeline.plausibility import screen, with_ground_sigma

    start = time.perf_counter()
    objects = result.objects
    foot, head, ok = foot_head_from_keypoints(objects.xyxy[rows], keypoints)
    used_rows = rows[ok]
    keypoints_used = np.zeros(len(objects), np.bool_)
    keypoints_used[used_rows] = True
    if used_rows.size:
        new = estimate_heights_from_points(foot[ok], head[ok], result.geometry,
                                           method=options.method, sigma_px=options.sigma_px)
        new = with_ground_sigma(new, result.geometry, options.rules)
        objects = objects.splice(used_rows, objects[used_rows].measured_as(new))
        if not options.include_implausible:
            # The re-measured people's raw heights are new; every other object keeps its own
            # (an object the first screen flagged has no height_m left to take it from).
            raw = objects.height_m.copy()
            if objects.height_raw_m is not None:
                others = np.ones(len(objects), dtype=np.bool_)
                others[used_rows] = False
                raw[others] = objects.height_raw_m[others]
            objects = screen(objects.with_columns(height_raw_m=raw), options.rules)
    timings = dict(result.timings_ms)
    timings["pose"] = pose_ms + (time.perf_counter() - start) * 1000.0
    timings["total"] = timings.get("total", 0.0) + timings["pose"]
    return dataclasses.replace(
        result, timings_ms=timings,
        objects=objects.with_columns(keypoints_used=keypoints_used))

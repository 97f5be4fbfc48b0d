"""FrameResult to the JSON shape of /estimate, /stream and `mohe estimate --json`."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from app.pipeline.estimate import FrameResult


def _finite_or_none(values: np.ndarray, digits: int) -> list[float | None]:
    rounded = np.round(values.astype(np.float64), digits)
    return [None if not math.isfinite(v) else v for v in rounded.tolist()]


def result_to_dict(result: FrameResult, *, model: str) -> dict[str, Any]:
    """The response body: camera, frame, objects[], counts, timings_ms, model, method.

    Heights are null where not measurable (outside the ROI, foot above the horizon, …) or
    implausible, with ``reason`` saying why; ``height_raw_m`` is the geometry's value before
    the plausibility check (equal to ``height_m`` for a plausible object); every number is
    in metres or pixels as its name says. ``label`` is the class the box's size and scores
    agree on; where the detector called it otherwise its class is ``detector_label``, and
    ``label_confidence`` is the label's posterior share. ``counts`` is the measured objects
    by class. With
    people=keypoints each object also says what it was ``measured_from`` (box or keypoints).
    """
    det, h = result.detections, result.heights
    n = len(det)
    boxes = np.round(det.xyxy.astype(np.float64), 2).tolist()
    feet = np.round(h.foot_px, 2).tolist()
    heads = np.round(h.head_px, 2).tolist()
    ground = np.round(h.ground_xz_m, 4)
    ground_ok: npt.NDArray[np.bool_] = np.all(np.isfinite(ground), axis=1)
    ground_list = ground.tolist()
    heights = _finite_or_none(h.height_m, 4)
    raw = _finite_or_none(h.height_m if result.height_raw_m is None else result.height_raw_m, 4)
    measured = np.isfinite(h.height_m)
    sigmas = _finite_or_none(np.where(measured, h.height_sigma_m, np.nan), 4)
    sigmas_pixel = _finite_or_none(np.where(measured, h.height_sigma_pixel_m, np.nan), 4)
    sigmas_calibration = _finite_or_none(
        np.where(measured, h.height_sigma_calibration_m, np.nan), 4)
    distances = _finite_or_none(h.distance_m, 4)
    confidence = np.round(det.confidence.astype(np.float64), 4).tolist()
    labels = det.labels
    class_ids = det.class_id.tolist()
    in_roi = h.in_roi.tolist()
    tracks = (
        [t if t >= 0 else None for t in result.track_id.tolist()]
        if result.track_id is not None
        else [None] * n
    )
    track_heights = (
        _finite_or_none(result.track_height_m, 4)
        if result.track_height_m is not None
        else [None] * n
    )
    objects = [
        {
            "label": labels[i],
            "class_id": class_ids[i],
            "confidence": confidence[i],
            "box": boxes[i],
            "foot_px": feet[i],
            "head_px": heads[i],
            "in_roi": in_roi[i],
            "distance_m": distances[i],
            "ground_xz_m": ground_list[i] if bool(ground_ok[i]) else None,
            "height_m": heights[i],
            "height_raw_m": raw[i],
            "height_sigma_m": sigmas[i],
            "height_sigma_pixel_m": sigmas_pixel[i],
            "height_sigma_calibration_m": sigmas_calibration[i],
            "reason": h.reason[i],
            "track_id": tracks[i],
            "track_height_m": track_heights[i],
        }
        for i in range(n)
    ]
    names = det.class_names
    if result.detector_class_id is not None:
        for obj, own, now in zip(objects, result.detector_class_id.tolist(), class_ids,
                                 strict=True):
            if own != now:
                obj["detector_label"] = names[own] if own < len(names) else str(own)
    if result.label_confidence is not None:
        for obj, p in zip(objects, np.round(result.label_confidence, 4).tolist(), strict=True):
            obj["label_confidence"] = p
    if result.keypoints_used is not None:  # people=keypoints; a box response stays as it was
        for obj, used in zip(objects, result.keypoints_used.tolist(), strict=True):
            obj["measured_from"] = "keypoints" if used else "box"
    return {
        "camera": result.camera,
        "frame": {"width": result.width, "height": result.height},
        "objects": objects,
        "counts": result.counts,
        "timings_ms": {k: round(v, 3) for k, v in result.timings_ms.items()},
        "model": model,
        "method": result.method,
    }

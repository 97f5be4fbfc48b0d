"""Match detector boxes to KITTI labels by class family and IoU.

Families (KITTI type ↔ COCO detector class):
- ``car``: Car, Van, Truck ↔ car, truck, bus, train (COCO splits vehicles differently from KITTI,
  and a van is a "car" or a "truck" to a COCO model depending on its shape);
- ``person``: Pedestrian, Person_sitting ↔ person that is not riding a bicycle;
- ``cyclist``: Cyclist ↔ a person riding a bicycle, scored as the union of both boxes,
  because KITTI's Cyclist box (and its 3D height) spans rider and bicycle down to the wheels.
A person rides a bicycle (see :func:`rider_pairs`) when at least ``RIDER_MIN_OVERLAP`` of the
person box lies inside the bicycle box and the person's centre is above the bicycle's
x-range: the legs of a rider overlap the frame, a pedestrian next to a bicycle rarely does.
Other KITTI types (Tram, Misc) have no COCO counterpart and are never matched.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from app.core.types import F64, I64
from app.detection.boxes import box_area, box_intersection, box_iou
from app.tracking.association import greedy_match

KITTI_FAMILY: dict[str, str] = {
    "Car": "car",
    "Van": "car",
    "Truck": "car",
    "Pedestrian": "person",
    "Person_sitting": "person",
    "Cyclist": "cyclist",
}
# "train" too: a COCO model calls a far truck "bus" or "train", and the plausibility check
# keeps the more confident of the two boxes (app.pipeline.plausibility.CLASS_GROUPS).
DETECTOR_FAMILY: dict[str, str] = {
    "car": "car", "truck": "car", "bus": "car", "train": "car", "person": "person",
}
# The COCO classes an evaluation asks the detector for: the families plus bicycles for riders.
DETECTOR_CLASSES: tuple[str, ...] = ("car", "truck", "bus", "train", "person", "bicycle")
CYCLIST_LABEL = "person+bicycle"
MATCH_IOU = 0.5
RIDER_MIN_OVERLAP = 0.3
# A measured box overlapping no labelled box (any type, DontCare included) at least this
# much is a false measured object: looser than MATCH_IOU, so a box that is merely loose
# around a labelled object is not counted as junk.
FALSE_MEASURED_IOU = 0.3


def rider_pairs(person_xyxy: npt.ArrayLike, bicycle_xyxy: npt.ArrayLike) -> tuple[I64, I64]:
    """Pair each riding person with one bicycle.

    person_xyxy: (P, 4) and bicycle_xyxy: (B, 4) boxes in px. Returns (K,) person and (K,)
    bicycle indices; the score is the fraction of the person box inside the bicycle box.
    """
    person = np.asarray(person_xyxy, dtype=np.float64).reshape(-1, 4)
    bicycle = np.asarray(bicycle_xyxy, dtype=np.float64).reshape(-1, 4)
    with np.errstate(divide="ignore", invalid="ignore"):
        inside = box_intersection(person, bicycle) / box_area(person)[:, None]
    centre_x = (person[:, 0] + person[:, 2])[:, None] / 2.0
    above = (centre_x >= bicycle[None, :, 0]) & (centre_x <= bicycle[None, :, 2])
    score = np.where(above & np.isfinite(inside), inside, -np.inf)
    return greedy_match(score, RIDER_MIN_OVERLAP)


def union_boxes(a_xyxy: npt.ArrayLike, b_xyxy: npt.ArrayLike) -> F64:
    """(K, 4) smallest boxes holding a[k] (K, 4) and b[k] (K, 4)."""
    a = np.asarray(a_xyxy, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b_xyxy, dtype=np.float64).reshape(-1, 4)
    return np.concatenate([np.minimum(a[:, :2], b[:, :2]), np.maximum(a[:, 2:], b[:, 2:])], axis=1)


def match_by_family(
    label_xyxy: npt.ArrayLike,
    label_family: tuple[str | None, ...],
    candidate_xyxy: npt.ArrayLike,
    candidate_family: tuple[str | None, ...],
    iou_threshold: float = MATCH_IOU,
) -> tuple[I64, F64]:
    """Match labels (N, 4) to candidate boxes (M, 4) one to one within a class family.

    A family of None never matches. Returns (N,) int64 candidate index per label (-1 when
    unmatched) and (N,) float64 IoU with it (0 when unmatched); greedy, best IoU first.
    """
    labels = np.asarray(label_xyxy, dtype=np.float64).reshape(-1, 4)
    candidates = np.asarray(candidate_xyxy, dtype=np.float64).reshape(-1, 4)
    if len(label_family) != labels.shape[0] or len(candidate_family) != candidates.shape[0]:
        raise ValueError(
            f"families must have one entry per box: {len(label_family)} labels for "
            f"{labels.shape[0]} boxes, {len(candidate_family)} candidates for "
            f"{candidates.shape[0]} boxes"
        )
    lf = np.array([f if f is not None else "" for f in label_family], dtype=object)
    cf = np.array([f if f is not None else "" for f in candidate_family], dtype=object)
    same = (lf[:, None] == cf[None, :]) & (lf[:, None] != "")
    iou = box_iou(labels, candidates)
    rows, cols = greedy_match(np.where(same, iou, -np.inf), iou_threshold)
    index = np.full(labels.shape[0], -1, np.int64)
    best = np.zeros(labels.shape[0], np.float64)
    index[rows] = cols
    best[rows] = iou[rows, cols]
    return index, best


def false_measured(
    measured_xyxy: npt.ArrayLike,
    labelled_xyxy: npt.ArrayLike,
    iou_threshold: float = FALSE_MEASURED_IOU,
) -> npt.NDArray[np.bool_]:
    """(M,) True for each measured box (M, 4) whose IoU with every labelled box (L, 4),
    of any type including DontCare regions, stays below ``iou_threshold``."""
    measured = np.asarray(measured_xyxy, dtype=np.float64).reshape(-1, 4)
    labelled = np.asarray(labelled_xyxy, dtype=np.float64).reshape(-1, 4)
    if labelled.shape[0] == 0:
        return np.ones(measured.shape[0], np.bool_)
    return np.asarray(box_iou(measured, labelled).max(axis=1) < iou_threshold, np.bool_)

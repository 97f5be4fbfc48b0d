"""Run the height pipeline over KITTI frames and score it against the labels.

Every frame goes through ``app.pipeline.estimate`` — ``estimate_frame`` for detector boxes,
``measure`` for labelled boxes — the code ``/estimate`` runs, with a profile built from the
frame's calibration: K from P2 (rectified: no distortion) and the road plane moved from
camera-0 into camera-2 coordinates (the labels' frame is camera 0; image_2 is camera 2).
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from app.core.types import F64, I64
from app.detection.types import Detections
from app.evaluation.kitti import (
    KittiCalib,
    KittiLabels,
    plane_in_cam2,
    png_size,
    read_calib,
    read_object_labels,
    read_plane,
    read_tracking_labels,
)
from app.evaluation.matching import (
    CYCLIST_LABEL,
    DETECTOR_CLASSES,
    DETECTOR_FAMILY,
    KITTI_FAMILY,
    false_measured,
    match_by_family,
    rider_pairs,
    union_boxes,
)
from app.evaluation.report import ObjectScores

if TYPE_CHECKING:
    from app.camera.profile import CameraProfile
    from app.pipeline.estimate import FrameResult
    from app.pipeline.options import EstimateOptions
    from app.pipeline.service import MeasureService
    from app.pipeline.track import FrameTracker



@dataclass(frozen=True)
class KittiFrame:
    """One frame to evaluate: its image, calibration, road plane (camera 0) and labels.

    labels are the objects (no DontCare); labelled_xyxy (L, 4) px is every labelled box of
    the frame, DontCare regions included, for counting false measured objects.
    """

    index: int
    image_path: Path
    calib: KittiCalib
    plane_cam0: F64 | None
    labels: KittiLabels
    labelled_xyxy: F64 = field(default_factory=lambda: np.zeros((0, 4)))


def object_frames(root: str | Path) -> list[KittiFrame]:
    """The frames of a KITTI object folder (image_2, calib, label_2, optional planes)."""
    root = Path(root)
    label_dir = root / "label_2"
    if not label_dir.is_dir():
        raise FileNotFoundError(f"{root}: no label_2/ folder (is this a KITTI object folder?)")
    frames = []
    for label_path in sorted(label_dir.glob("*.txt")):
        stem = label_path.stem
        plane_path = root / "planes" / f"{stem}.txt"
        labels = read_object_labels(label_path)
        frames.append(
            KittiFrame(
                index=int(stem),
                image_path=root / "image_2" / f"{stem}.png",
                calib=read_calib(root / "calib" / f"{stem}.txt"),
                plane_cam0=read_plane(plane_path) if plane_path.is_file() else None,
                labels=labels.objects(),
                labelled_xyxy=labels.box_xyxy.astype(np.float64),
            )
        )
    return frames


def tracking_frames(root: str | Path, sequence: str) -> list[KittiFrame]:
    """The frames of one KITTI tracking sequence (image_02/SEQ, calib/SEQ, label_02/SEQ)."""
    root = Path(root)
    image_dir = root / "image_02" / sequence
    if not image_dir.is_dir():
        raise FileNotFoundError(f"{root}: no image_02/{sequence}/ folder")
    calib = read_calib(root / "calib" / f"{sequence}.txt")
    labels = read_tracking_labels(root / "label_02" / f"{sequence}.txt")
    objects = labels.objects()
    return [
        KittiFrame(int(p.stem), p, calib, None, objects.in_frame(int(p.stem)),
                   labels.in_frame(int(p.stem)).box_xyxy.astype(np.float64))
        for p in sorted(image_dir.glob("*.png"))
    ]


def frame_profile(
    frame: KittiFrame, plane_cam0: F64, *, input_mode: str | None = None,
    ground_sigma_m: float = 0.0,
) -> CameraProfile:
    """The camera profile of one frame: K from P2, ``plane_cam0`` moved to camera 2;
    ``ground_sigma_m``: the road's σ off that plane 10 m ahead (0: none)."""
    from app.camera.profile import (
        CameraProfile,
        DetectorOptions,
        Ground,
        Intrinsics,
        Plausibility,
    )

    width, height = png_size(frame.image_path)
    plane = plane_in_cam2(plane_cam0, frame.calib.cam2_offset_m)
    return CameraProfile(
        id=f"kitti-{frame.index:06d}",
        image_size=(width, height),
        intrinsics=Intrinsics(K=frame.calib.intrinsics.tolist()),
        ground=Ground(plane=plane.tolist()),
        detector=DetectorOptions(input_mode=input_mode) if input_mode else None,
        plausibility=Plausibility(ground_sigma_m=ground_sigma_m) if ground_sigma_m else None,
    )


@dataclass(frozen=True)
class FrameScore:
    """The scores of one frame's labels and the pipeline's time for it (ms, wall clock).

    false_labels: the class name of each false measured object of the frame (a measured
    box overlapping no labelled box, see ``matching.false_measured``); empty for labelled
    boxes. false_xyxy (F, 4) px and false_height_m (F,) m: their boxes and heights.
    """

    scores: ObjectScores
    pipeline_ms: float
    false_labels: tuple[str, ...] = ()
    false_xyxy: F64 = field(default_factory=lambda: np.zeros((0, 4)))
    false_height_m: F64 = field(default_factory=lambda: np.zeros(0))


def score_frames(
    frames: Sequence[KittiFrame],
    planes_cam0: Sequence[F64],
    options: EstimateOptions,
    *,
    service: MeasureService,
    use_detector: bool = True,
    tracker: FrameTracker | None = None,
    input_mode: str | None = None,
    ground_sigma_m: float = 0.0,
) -> Iterator[FrameScore]:
    """Measure and score each frame in order through ``service`` (the code /estimate runs):
    the detector's boxes, or with ``use_detector`` False the labelled boxes.

    planes_cam0: one (4,) road plane per frame in camera-0 coordinates. ``tracker``, when
    given, sees every frame's result (feed one sequence to one tracker), after
    ``options.people`` = keypoints re-measured the detected people, as in the service;
    ``ground_sigma_m``: the road's σ off each frame's plane (see :func:`frame_profile`).
    """
    import cv2

    for frame, plane in zip(frames, planes_cam0, strict=True):
        profile = frame_profile(frame, plane, input_mode=input_mode,
                                ground_sigma_m=ground_sigma_m)
        width, height = profile.image_size
        if not use_detector:
            start = time.perf_counter()
            result = service.measure_boxes(
                _label_detections(frame.labels), profile,
                options.model_copy(update={"classes": None}), width=width, height=height,
            )
            elapsed_ms = (time.perf_counter() - start) * 1000.0
            if tracker is not None:
                result = tracker.update(result)
            names = tuple(t.lower() for t in result.detections.labels)
            cand = _Candidates.of(result, tuple(KITTI_FAMILY.get(t) for t in frame.labels.type),
                                  names)
            false_rows = np.zeros(0, np.int64)
        else:
            image = cv2.imread(str(frame.image_path), cv2.IMREAD_COLOR)
            if image is None:
                raise FileNotFoundError(f"{frame.image_path}: cannot read the image")
            bgr: npt.NDArray[np.uint8] = np.asarray(image, dtype=np.uint8)
            start = time.perf_counter()
            result = service.run(bgr, profile, options, tracker=tracker).result
            elapsed_ms = (time.perf_counter() - start) * 1000.0
            cand = _detector_candidates(result, profile, options, service)
            false_rows = _false_rows(result, frame.labelled_xyxy)
        labels = result.detections.labels
        yield FrameScore(
            _score(frame, cand, gt_boxes=not use_detector), elapsed_ms,
            tuple(labels[i] for i in false_rows.tolist()),
            result.detections.xyxy[false_rows].astype(np.float64),
            result.heights.height_m[false_rows].astype(np.float64),
        )


def _false_rows(result: FrameResult, labelled_xyxy: F64) -> npt.NDArray[np.int64]:
    """Rows of the measured objects (finite height) that overlap no labelled box."""
    measured = np.flatnonzero(np.isfinite(result.heights.height_m))
    false = false_measured(result.detections.xyxy[measured], labelled_xyxy)
    return measured[false].astype(np.int64)


def detector_options(options: EstimateOptions) -> EstimateOptions:
    """The options with the classes the families need (vehicles, people and bicycles)."""
    return options.model_copy(update={"classes": DETECTOR_CLASSES})


def every_class_options(options: EstimateOptions) -> EstimateOptions:
    """The options measuring every class the model knows, as a profile without ``classes``
    does; labels match only the families, every other measured box can be a false one."""
    return options.model_copy(update={"classes": None})


def _label_detections(labels: KittiLabels) -> Detections:
    """The labelled 2D boxes as detections (confidence 1, class = the KITTI type)."""
    names = tuple(sorted(set(labels.type)))
    index = {name: i for i, name in enumerate(names)}
    return Detections(
        labels.box_xyxy.astype(np.float32),
        np.ones(len(labels), np.float32),
        np.array([index[t] for t in labels.type], np.int64),
        names,
    )


@dataclass(frozen=True)
class _Candidates:
    """Measured boxes that labels may match (M boxes), index-aligned arrays."""

    xyxy: F64
    family: tuple[str | None, ...]
    label: tuple[str, ...]
    confidence: F64
    height_m: F64
    height_sigma_m: F64
    distance_m: F64
    track_id: I64
    track_height_m: F64

    @classmethod
    def of(
        cls, result: FrameResult, family: tuple[str | None, ...], label: tuple[str, ...]
    ) -> _Candidates:
        m = len(result.detections)
        return cls(
            xyxy=result.detections.xyxy.astype(np.float64),
            family=family,
            label=label,
            confidence=result.detections.confidence.astype(np.float64),
            height_m=result.heights.height_m,
            height_sigma_m=result.heights.height_sigma_m,
            distance_m=result.heights.distance_m,
            track_id=np.full(m, -1, np.int64) if result.track_id is None else result.track_id,
            track_height_m=(
                np.full(m, np.nan) if result.track_height_m is None else result.track_height_m
            ),
        )

    def __add__(self, other: _Candidates) -> _Candidates:
        return _Candidates(
            xyxy=np.concatenate([self.xyxy, other.xyxy]),
            family=self.family + other.family,
            label=self.label + other.label,
            **{
                name: np.concatenate([getattr(self, name), getattr(other, name)])
                for name in ("confidence", "height_m", "height_sigma_m", "distance_m",
                             "track_id", "track_height_m")
            },
        )


def _detector_candidates(
    result: FrameResult, profile: CameraProfile, options: EstimateOptions,
    service: MeasureService,
) -> _Candidates:
    """The detections by family, plus riders: a person on a bicycle measured as one box,
    the union of both (riders are not tracked; the person box is no pedestrian then)."""
    det = result.detections
    names = np.array(det.labels, dtype=object)
    person, bicycle = np.flatnonzero(names == "person"), np.flatnonzero(names == "bicycle")
    p_idx, b_idx = rider_pairs(det.xyxy[person], det.xyxy[bicycle])
    riders = Detections(
        union_boxes(det.xyxy[person[p_idx]], det.xyxy[bicycle[b_idx]]).astype(np.float32),
        np.minimum(det.confidence[person[p_idx]], det.confidence[bicycle[b_idx]]),
        det.class_id[person[p_idx]],
        det.class_names,
    )
    measured = service.measure_boxes(
        riders, profile, options.model_copy(update={"classes": ("person",), "conf": 0.0}),
        width=result.width, height=result.height,
    )
    riding = set(person[p_idx].tolist())
    # Objects the plausibility check flagged are no measurement a label could match.
    plausible = result.plausible.tolist()
    family = tuple(
        None if i in riding or not plausible[i] else DETECTOR_FAMILY.get(name)
        for i, name in enumerate(names)
    )
    k = len(measured.detections)
    return _Candidates.of(result, family, tuple(names.tolist())) + _Candidates.of(
        measured, ("cyclist",) * k, (CYCLIST_LABEL,) * k
    )


def _score(frame: KittiFrame, cand: _Candidates, *, gt_boxes: bool) -> ObjectScores:
    """Match the frame's labels to the candidate boxes and collect one entry per label."""
    labels = frame.labels
    n = len(labels)
    families = tuple(KITTI_FAMILY.get(t) for t in labels.type)
    if gt_boxes:
        # measure() keeps every labelled box in order: label i is box i; types without a
        # family (Misc, Tram) stay unmatched, as they would with a detector.
        has_family = np.array([f is not None for f in families], np.bool_)
        index = np.where(has_family, np.arange(n), -1).astype(np.int64)
        iou = has_family.astype(np.float64)
    else:
        index, iou = match_by_family(labels.box_xyxy, families, cand.xyxy, cand.family)
    matched = index >= 0
    pick = np.where(matched, index, 0)

    def take(values: F64) -> F64:
        return np.where(matched, values[pick], np.nan) if values.size else np.full(n, np.nan)

    return ObjectScores(
        frame=labels.frame.copy(),
        type=labels.type,
        truncated=labels.truncated.copy(),
        occluded=labels.occluded.copy(),
        clean=labels.clean,
        gt_height_m=labels.height_m,
        gt_distance_m=labels.distance_m(frame.calib.cam2_offset_m),
        matched=matched,
        iou=iou,
        label=tuple(cand.label[i] if m else "" for i, m in zip(pick, matched, strict=True)),
        confidence=take(cand.confidence),
        est_height_m=take(cand.height_m),
        height_sigma_m=take(cand.height_sigma_m),
        est_distance_m=take(cand.distance_m),
        gt_track_id=labels.track_id.copy(),
        track_id=np.where(matched, cand.track_id[pick] if cand.track_id.size else -1, -1),
        track_height_m=take(cand.track_height_m),
    )

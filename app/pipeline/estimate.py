"""The one code path from a frame to heights, shared by /estimate, /stream, the CLI and eval."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from app.core.errors import InferenceFailed, InvalidOption, MoheError
from app.detection.types import Detections
from app.geometry.henet import HeightEstimates
from app.pipeline.objects import Objects
from app.pipeline.plan import DetectorLike as DetectorLike  # what the stages need of a detector
from app.pipeline.plan import (
    FrameOptions,
    FramePlan,
    fit_geometry,
    frame_options,
    plan_image,
)

if TYPE_CHECKING:
    from app.camera.profile import CameraProfile
    from app.detection.detector import InferenceOutputs, PreparedFrame
    from app.geometry.camera import CameraGeometry
    from app.pipeline.options import EstimateOptions
    from app.pipeline.plausibility import PlausibilityRules

@dataclass(frozen=True)
class FrameResult:
    """Heights of one frame: its N ``objects`` (:class:`app.pipeline.objects.Objects`, one
    column per per-object field).

    geometry: the camera geometry the heights were measured with, scaled to this frame's
    ``width`` × ``height`` (so its ROI is the one ``objects.in_roi`` was decided with).
    image_bgr: the decoded frame (H, W, 3) uint8 when the pipeline decoded it, for drawing.
    The properties below the fields are read-only views of ``objects``.
    """

    camera: str
    width: int
    height: int
    objects: Objects
    method: str
    geometry: CameraGeometry
    timings_ms: dict[str, float] = field(default_factory=dict)
    image_bgr: npt.NDArray[np.uint8] | None = field(default=None, repr=False)
    #: (T, 4) int64 frame px of the high-resolution inputs the detector ran (tiles, guided
    #: regions), None for one whole-frame input; drawn by ``annotate=tiles``.
    tiles_px: npt.NDArray[np.int64] | None = None

    @cached_property
    def detections(self) -> Detections:
        """The objects' boxes, scores and (size-aware) classes."""
        return self.objects.detections

    @cached_property
    def heights(self) -> HeightEstimates:
        """The objects' measurements (foot, head, ROI, distance, height, σ, reason)."""
        return self.objects.heights(self.method)

    @property
    def track_id(self) -> npt.NDArray[np.int64] | None:
        """(N,) track ids, -1 for none; None when the frame was not tracked."""
        return self.objects.track_id

    @property
    def track_height_m(self) -> npt.NDArray[np.float64] | None:
        """(N,) each object's track height, m; None when the frame was not tracked."""
        return self.objects.track_height_m

    @property
    def height_raw_m(self) -> npt.NDArray[np.float64] | None:
        """(N,) heights before the plausibility check; None where nothing was checked."""
        return self.objects.height_raw_m

    @property
    def keypoints_used(self) -> npt.NDArray[np.bool_] | None:
        """(N,) foot and head from the person's keypoints; None without people=keypoints."""
        return self.objects.keypoints_used

    @property
    def detector_class_id(self) -> npt.NDArray[np.int64] | None:
        """(N,) the detector's own classes; None where no box was relabelled."""
        return self.objects.detector_class_id

    @property
    def label_confidence(self) -> npt.NDArray[np.float64] | None:
        """(N,) each label's posterior share; None without top classes."""
        return self.objects.label_confidence

    @property
    def plausible(self) -> npt.NDArray[np.bool_]:
        """(N,) False for the objects the plausibility check flagged (implausible height,
        box too small, duplicate): they stay in the result but enter no track, metric or
        count."""
        from app.pipeline.plausibility import REASONS

        return np.array([r not in REASONS for r in self.objects.reason.tolist()],
                        dtype=np.bool_)

    @property
    def detector_detections(self) -> Detections:
        """The boxes with the classes the detector gave them, before any size-aware
        relabelling: what a calibration of this very camera may trust (the sizes that
        relabel a box come from the geometry being fitted)."""
        objects = self.objects
        if objects.detector_class_id is None:
            return objects.detections
        return objects.with_columns(class_id=objects.detector_class_id).detections

    @property
    def counts(self) -> dict[str, int]:
        """Measured objects (a finite, plausible height) by class name."""
        measured = np.flatnonzero(np.isfinite(self.objects.height_m))
        labels = self.objects.labels
        out: dict[str, int] = {}
        for i in measured.tolist():
            out[labels[i]] = out.get(labels[i], 0) + 1
        return out


def measure(
    detections: Detections,
    profile: CameraProfile,
    options: EstimateOptions,
    *,
    width: int,
    height: int,
    timings_ms: dict[str, float] | None = None,
) -> FrameResult:
    """Filter boxes by class and confidence, then measure their heights with HE-Net.

    detections: boxes in pixels of a ``width`` × ``height`` frame of this camera; a frame
    of another size with the profile's aspect ratio uses the camera's scaled geometry.
    Heights outside their class's plausible range come back NaN with their reason
    (:mod:`app.pipeline.plausibility`) unless ``options.include_implausible``.
    """
    settled = frame_options(profile, options, detections.class_names)
    return measure_detections(detections, settled, fit_geometry(profile, width, height),
                              timings_ms=timings_ms)


def measure_detections(
    detections: Detections,
    options: FrameOptions,
    geometry: CameraGeometry,
    *,
    timings_ms: dict[str, float] | None = None,
) -> FrameResult:
    """`measure` with the options settled and the camera's geometry at the frame's size
    (``geometry.image_size``): what a planned frame's last stage runs."""
    from app.geometry.henet import estimate_heights
    from app.pipeline.plausibility import screen, with_ground_sigma

    timings = dict(timings_ms or {})
    start = time.perf_counter()
    class_ids, conf = options.class_ids, options.conf
    keep = detections.confidence >= conf
    top = detections.top_class_id
    if class_ids is not None:
        # A box whose runner-up class is wanted may turn out to be one (labels below).
        keep &= (np.isin(detections.class_id, class_ids) if top is None
                 else np.isin(top, class_ids).any(axis=1))
    kept = detections[keep]
    heights = estimate_heights(kept.xyxy, geometry, method=options.method,
                               sigma_px=options.sigma_px)
    rules = options.rules
    heights = with_ground_sigma(heights, geometry, rules)
    objects = _size_labels(Objects.from_parts(kept, heights), rules, class_ids, conf)
    if not options.include_implausible:
        objects = screen(objects.with_columns(height_raw_m=objects.height_m), rules)
    timings["geometry"] = (time.perf_counter() - start) * 1000.0
    width, height = geometry.image_size
    return FrameResult(
        camera=options.profile.id,
        width=int(width),
        height=int(height),
        objects=objects,
        method=heights.method,
        geometry=geometry,
        timings_ms=timings,
    )


def _size_labels(
    objects: Objects, rules: PlausibilityRules, class_ids: npt.NDArray[np.int64] | None,
    conf: float,
) -> Objects:
    """The objects relabelled to the class their size and scores agree on, without those
    whose label is then not a wanted class; with the detector's own class ids (None where
    none changed) and each label's confidence (None without top classes). A runner-up
    class needs the score ``conf`` a detection needs."""
    from app.pipeline.labels import size_labels

    if objects.top_class_id is None or objects.top_score is None:
        return objects
    labels = size_labels(objects.top_class_id, objects.top_score, objects.height_m,
                         objects.height_sigma_m, objects.class_names, rules, class_ids, conf)
    wanted = (np.ones(len(objects), np.bool_) if class_ids is None
              else np.isin(labels.class_id, class_ids))
    changed = bool((labels.class_id != labels.detector_class_id)[wanted].any())
    relabelled = objects.with_columns(
        class_id=labels.class_id, label_confidence=labels.label_confidence,
        detector_class_id=labels.detector_class_id if changed else None,
    )
    return relabelled if wanted.all() else relabelled[wanted]


@dataclass(frozen=True)
class FrameJob:
    """A frame between the stages of ``estimate_frame``: prepared for the detector, not yet
    run. The stages can run on different threads: the inference executor then does nothing
    but session runs, back to back, while other frames are prepared and finished."""

    image_bgr: npt.NDArray[np.uint8]
    prepared: PreparedFrame
    plan: FramePlan
    decode_ms: float = 0.0


def prepare_frame(
    image_bgr: npt.NDArray[np.uint8],
    plan: FramePlan,
    detector: DetectorLike,
    *,
    decode_ms: float = 0.0,
    reduced: tuple[float, int, int] | None = None,
) -> FrameJob:
    """Stage 1: the frame (H, W, 3) uint8 BGR as the model inputs its ``plan`` lays out.

    reduced: (scale, width, height) when ``image_bgr`` is a width x height frame decoded at
    ``scale`` (``plan.reduce_to``); the detections then come out in the full frame's px.
    """
    with _detector_errors():
        prepared = detector.prepare(image_bgr, conf=plan.options.conf, plan=plan.input)
        if reduced is not None:
            prepared.from_reduced(*reduced)
    return FrameJob(image_bgr, prepared, plan, decode_ms)


def infer_frame(job: FrameJob, detector: DetectorLike, *, shared: bool = False) -> InferenceOutputs:
    """Stage 2: the session runs alone (what the inference executor runs); ``shared``:
    another frame's run goes on at the same time (``Detector.infer``)."""
    with _detector_errors():
        return detector.infer(job.prepared, shared=shared)


def finish_frame(job: FrameJob, detector: DetectorLike, outputs: InferenceOutputs) -> FrameResult:
    """Stage 3: the detections, filtered and measured."""
    with _detector_errors():
        output = detector.finish(job.prepared, outputs)
    result = measure_detections(
        output.detections, job.plan.options, job.plan.geometry,
        timings_ms={"decode": job.decode_ms, **output.timings_ms},
    )
    return replace(result, image_bgr=job.image_bgr, tiles_px=output.tiles_px)


def run_frame(
    image_bgr: npt.NDArray[np.uint8], plan: FramePlan, detector: DetectorLike,
) -> FrameResult:
    """The three stages of a planned frame in a row on this thread."""
    job = prepare_frame(image_bgr, plan, detector)
    return finish_frame(job, detector, infer_frame(job, detector))


def estimate_frame(
    image_bgr: npt.NDArray[np.uint8],
    profile: CameraProfile,
    detector: DetectorLike,
    options: EstimateOptions,
) -> FrameResult:
    """Detect objects in a BGR frame (H, W, 3) uint8 and measure their heights: the frame
    planned (`plan_image`) and its three stages in a row on this thread."""
    return run_frame(image_bgr, plan_image(image_bgr, profile, detector, options), detector)


@contextmanager
def _detector_errors() -> Iterator[None]:
    """Detector failures as the service's errors: a refused option (e.g. native on a
    fixed-size model) is InvalidOption; anything else (an ONNX Runtime failure) is
    InferenceFailed, which must not take the service down."""
    try:
        yield
    except MoheError:
        raise
    except ValueError as exc:
        raise InvalidOption(str(exc)) from exc
    except Exception as exc:
        detail = f"detector failed on this frame: {type(exc).__name__}: {exc}"
        raise InferenceFailed(detail) from exc

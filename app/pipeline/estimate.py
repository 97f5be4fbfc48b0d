"""The one code path from a frame to heights, shared by /estimate, /stream, the CLI and eval."""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import TYPE_CHECKING, Protocol

import numpy as np
import numpy.typing as npt

from app.core.errors import InferenceFailed, InvalidOption, MoheError
from app.detection.letterbox import fit_size
from app.detection.types import Detections
from app.geometry.henet import HeightEstimates
from app.pipeline.objects import Objects

if TYPE_CHECKING:
    from app.camera.profile import CameraProfile
    from app.detection.detector import (
        DetectorOutput,
        InferenceOutputs,
        InputPlan,
        ModelInfo,
        PreparedFrame,
    )
    from app.geometry.camera import CameraGeometry
    from app.pipeline.options import EstimateOptions
    from app.pipeline.plausibility import PlausibilityRules

#: The input mode when neither the request nor the camera's profile names one.
DEFAULT_INPUT_MODE = "guided"

class DetectorLike(Protocol):
    """What the pipeline needs of a detector (app.detection.detector.Detector is one)."""

    @property
    def class_names(self) -> tuple[str, ...]: ...

    @property
    def info(self) -> ModelInfo: ...

    def detect(
        self, image_bgr: npt.NDArray[np.uint8], *, input_mode: str | None = None,
        conf: float | None = None, regions: npt.ArrayLike | None = None,
        zoom_regions: npt.ArrayLike | None = None,
    ) -> DetectorOutput: ...

    def prepare(
        self, image_bgr: npt.NDArray[np.uint8], *, input_mode: str | None = None,
        conf: float | None = None, regions: npt.ArrayLike | None = None,
        zoom_regions: npt.ArrayLike | None = None,
    ) -> PreparedFrame: ...

    def infer(self, job: PreparedFrame, *, shared: bool = False) -> InferenceOutputs: ...

    def finish(self, job: PreparedFrame, outputs: InferenceOutputs) -> DetectorOutput: ...

    def plan(
        self, width: int, height: int, input_mode: str | None = None,
        regions: npt.ArrayLike | None = None, zoom_regions: npt.ArrayLike | None = None,
    ) -> InputPlan: ...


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


def resolve_classes(
    wanted: Sequence[str] | None, class_names: Sequence[str]
) -> npt.NDArray[np.int64] | None:
    """Class ids for the wanted names (None = every class); InvalidOption names unknown ones."""
    if wanted is None:
        return None
    index = {name: i for i, name in enumerate(class_names)}
    unknown = [name for name in wanted if name not in index]
    if unknown:
        raise InvalidOption(
            f"unknown class {', '.join(map(repr, unknown))}; the model knows "
            f"{len(class_names)} classes, e.g. {', '.join(class_names[:5])}"
        )
    return np.array([index[name] for name in wanted], dtype=np.int64)


def check_options(
    options: EstimateOptions, profile: CameraProfile, class_names: Sequence[str]
) -> npt.NDArray[np.int64] | None:
    """Refuse options this camera cannot serve (InvalidOption, 422), before any work.

    Returns the class ids to keep (None = every class), from the options or the profile.
    """
    if options.method == "vertical" and profile.geometry().pose is None:
        raise InvalidOption(
            f"method 'vertical': allowed auto, mohe; camera {profile.id!r} has a "
            f"{profile.ground.kind} ground (no rigid pose, which vertical needs)"
        )
    wanted = options.classes if options.classes is not None else profile.classes
    return resolve_classes(wanted, class_names)


def frame_geometry(profile: CameraProfile, width: int, height: int) -> CameraGeometry:
    """The camera's geometry for a ``width`` × ``height`` frame (scaled from the profile's
    image size); InvalidOption when the aspect ratio differs."""
    geometry = profile.geometry()
    if (width, height) != tuple(profile.image_size):
        try:
            geometry = geometry.scaled_to(width, height)
        except ValueError as exc:
            raise InvalidOption(f"frame size does not fit camera {profile.id!r}: {exc}") from exc
    return geometry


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
    from app.geometry.henet import estimate_heights
    from app.pipeline.plausibility import rules_for, screen

    timings = dict(timings_ms or {})
    start = time.perf_counter()
    class_ids = check_options(options, profile, detections.class_names)
    conf = profile.confidence if options.conf is None else options.conf
    keep = detections.confidence >= conf
    top = detections.top_class_id
    if class_ids is not None:
        # A box whose runner-up class is wanted may turn out to be one (labels below).
        keep &= (np.isin(detections.class_id, class_ids) if top is None
                 else np.isin(top, class_ids).any(axis=1))
    kept = detections[keep]
    geometry = frame_geometry(profile, width, height)
    sigma = options.sigma_px if options.sigma_px is not None else profile.sigma_px
    heights = estimate_heights(kept.xyxy, geometry, method=options.method, sigma_px=sigma)
    rules = rules_for(profile, options.classes)
    objects = _size_labels(Objects.from_parts(kept, heights), rules, class_ids, conf)
    if not options.include_implausible:
        objects = screen(objects.with_columns(height_raw_m=objects.height_m), rules)
    timings["geometry"] = (time.perf_counter() - start) * 1000.0
    return FrameResult(
        camera=profile.id,
        width=width,
        height=height,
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
    class needs the score ``conf``, a class the request names MIN_ALTERNATIVE_SCORE."""
    from app.pipeline.labels import MIN_ALTERNATIVE_SCORE, size_labels

    if objects.top_class_id is None or objects.top_score is None:
        return objects
    least = np.full(len(objects.class_names), conf)
    if class_ids is not None:
        least[class_ids] = min(conf, MIN_ALTERNATIVE_SCORE)
    labels = size_labels(objects.top_class_id, objects.top_score, objects.height_m,
                         objects.height_sigma_m, objects.class_names, rules, class_ids, least)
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
    profile: CameraProfile
    options: EstimateOptions
    decode_ms: float = 0.0


def prepare_frame(
    image_bgr: npt.NDArray[np.uint8],
    profile: CameraProfile,
    detector: DetectorLike,
    options: EstimateOptions,
    *,
    decode_ms: float = 0.0,
    reduced: tuple[float, int, int] | None = None,
) -> FrameJob:
    """Stage 1: the frame (H, W, 3) uint8 BGR as model inputs for its input mode.

    reduced: (scale, width, height) when ``image_bgr`` is a width x height frame decoded at
    ``scale`` (``reduced_decode_size``); the detections then come out in the full frame's px.
    """
    conf = profile.confidence if options.conf is None else options.conf
    input_mode, regions = _input_plan(image_bgr, profile, detector, options)
    zoom = None
    if input_mode == "guided":
        height, width = image_bgr.shape[:2]
        zoom = camera_zoom_regions(profile, detector, options, width, height)
    with _detector_errors():
        if zoom is None:  # as every detector takes it
            prepared = detector.prepare(image_bgr, input_mode=input_mode, conf=conf,
                                        regions=regions)
        else:
            prepared = detector.prepare(image_bgr, input_mode=input_mode, conf=conf,
                                        regions=regions, zoom_regions=zoom)
        if reduced is not None:
            prepared.from_reduced(*reduced)
    return FrameJob(image_bgr, prepared, profile, options, decode_ms)


def input_mode_of(profile: CameraProfile, options: EstimateOptions) -> str:
    """The input mode a frame of this camera runs: the request's, else the profile's, else
    the default."""
    settings = profile.detector
    return options.input_mode or (settings.input_mode if settings else None) or DEFAULT_INPUT_MODE


def reduced_decode_size(
    profile: CameraProfile, detector: DetectorLike, options: EstimateOptions,
    width: int, height: int,
) -> tuple[int, int] | None:
    """The (width, height) px a width x height frame need be decoded at when its input mode
    never looks at full resolution (``fixed``: the whole frame letterboxed into the model
    size), else None. The caller decodes a JPEG at the smallest DCT scale covering it."""
    if input_mode_of(profile, options) != "fixed":
        return None
    plan = detector.plan(width, height, "fixed")
    size = fit_size(width, height, plan.width_px, plan.height_px)
    return None if size[0] >= width or size[1] >= height else size


def infer_frame(job: FrameJob, detector: DetectorLike, *, shared: bool = False) -> InferenceOutputs:
    """Stage 2: the session runs alone (what the inference executor runs); ``shared``:
    another frame's run goes on at the same time (``Detector.infer``)."""
    with _detector_errors():
        return detector.infer(job.prepared, shared=shared)


def finish_frame(job: FrameJob, detector: DetectorLike, outputs: InferenceOutputs) -> FrameResult:
    """Stage 3: the detections, filtered and measured."""
    with _detector_errors():
        output = detector.finish(job.prepared, outputs)
    result = measure(
        output.detections, job.profile, job.options, width=job.prepared.width,
        height=job.prepared.height, timings_ms={"decode": job.decode_ms, **output.timings_ms},
    )
    return replace(result, image_bgr=job.image_bgr, tiles_px=output.tiles_px)


def estimate_frame(
    image_bgr: npt.NDArray[np.uint8],
    profile: CameraProfile,
    detector: DetectorLike,
    options: EstimateOptions,
    *,
    decode_ms: float = 0.0,
    reduced: tuple[float, int, int] | None = None,
) -> FrameResult:
    """Detect objects in a BGR frame (H, W, 3) uint8 and measure their heights: the three
    stages in a row on this thread. ``reduced``: as for ``prepare_frame``."""
    job = prepare_frame(image_bgr, profile, detector, options, decode_ms=decode_ms,
                        reduced=reduced)
    return finish_frame(job, detector, infer_frame(job, detector))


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


def _input_plan(
    image_bgr: npt.NDArray[np.uint8],
    profile: CameraProfile,
    detector: DetectorLike,
    options: EstimateOptions,
) -> tuple[str, npt.NDArray[np.int64] | None]:
    """The input mode of this frame (request, else profile, else the default) and, for
    ``guided``, the regions the camera's geometry calls for."""
    mode = input_mode_of(profile, options)
    if mode != "guided":
        return mode, None
    height, width = image_bgr.shape[:2]
    return mode, camera_regions(profile, detector, width, height)


def camera_regions(
    profile: CameraProfile, detector: DetectorLike, width: int, height: int
) -> npt.NDArray[np.int64]:
    """(R, 4) int64 frame px: the regions ``guided`` runs at native resolution for a
    width x height frame of this camera (its band; cached per camera and size). Raises
    InvalidOption for a frame whose aspect ratio is not the camera's."""
    from app.pipeline.guided import MIN_OBJECT_HEIGHT_M, guided_regions, tallest_object_m

    settings = profile.detector
    min_height = (settings.min_object_height_m if settings else None) or MIN_OBJECT_HEIGHT_M
    try:
        return guided_regions(profile.geometry(), width, height, detector.info.input_size,
                              min_height, dynamic=detector.info.dynamic_hw,
                              max_height_m=tallest_object_m(profile))
    except ValueError as exc:  # a frame whose aspect ratio is not the camera's
        raise InvalidOption(f"frame size does not fit camera {profile.id!r}: {exc}") from exc


def camera_zoom_regions(
    profile: CameraProfile, detector: DetectorLike, options: EstimateOptions,
    width: int, height: int,
) -> npt.NDArray[np.int64] | None:
    """(Z, 4) int64 frame px ``guided`` runs upscaled (``GUIDED_ZOOM``) for a request: where
    the smallest class it names (the request's classes, else the profile's) is under the
    detector's reliable size at native resolution, nearest rows first within
    ``ZOOM_BUDGET_PX``. None when no named class is smaller than the height the band is
    planned for (a camera of people and vehicles pays nothing extra) or the model has a
    fixed input size."""
    from app.detection.detector import GUIDED_ZOOM
    from app.pipeline.guided import MIN_OBJECT_HEIGHT_M, typical_height_m, zoom_regions
    from app.pipeline.plausibility import rules_for

    named = options.classes if options.classes is not None else profile.classes
    if not named or not detector.info.dynamic_hw:
        return None
    rules = rules_for(profile, named)
    typical = [typical_height_m(*bounds) for name in named
               if (bounds := rules.ranges_m.get(name)) is not None]
    settings = profile.detector
    planned = (settings.min_object_height_m if settings else None) or MIN_OBJECT_HEIGHT_M
    if not typical or min(typical) >= planned:
        return None
    try:
        return zoom_regions(profile.geometry(), width, height, min(typical), zoom=GUIDED_ZOOM)
    except ValueError as exc:  # a frame whose aspect ratio is not the camera's
        raise InvalidOption(f"frame size does not fit camera {profile.id!r}: {exc}") from exc

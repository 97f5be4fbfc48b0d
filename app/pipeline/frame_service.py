"""The frame path: one frame of a camera admitted, decoded, prepared, detected and measured.

`FrameService` takes bytes or a BGR array → plan (`app.pipeline.plan`, once, from the header
or the array's shape) → decode → detect → measure → FrameResult, one sequence of stages
(``_stages``) driven by ``run`` (synchronous, on the caller's thread, for the CLI and eval)
and ``run_async`` (the service's path: frames refused from their header when they would cost
too much, then admitted up to ``inference_workers + 1`` at once and, for frames over 4K UHD,
MOHE_MAX_PIXELS decoded pixels, decoding on a worker thread, the detector on the inference executor,
`InferenceLanes`). With people=keypoints, MoveNet runs on the plausible person boxes only,
its session on the inference executor too. Listeners are told of every measured frame of a
registered camera.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import time
from collections.abc import Callable, Generator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import numpy.typing as npt

from app.camera.profile import CameraProfile
from app.core.config import Settings
from app.core.errors import ImageError, InferenceFailed, InvalidOption, PayloadTooLarge
from app.core.inflight import PixelBudget
from app.core.memory import PEAK_FRAME_PX, note_peak
from app.core.metrics import Metrics
from app.core.paths import POSE_MODEL
from app.core.types import F64
from app.detection.types import Detections
from app.pipeline.admit import FrameLimits, admit, cap_objects
from app.pipeline.camera_registry import Camera, CameraEntry, CameraRegistry
from app.pipeline.decode import ImageHeader, decode_image, read_header
from app.pipeline.detector_sessions import DetectorSessions, InferenceLanes, pose_model_path
from app.pipeline.estimate import (
    FrameJob,
    FrameResult,
    finish_frame,
    measure,
    prepare_frame,
    run_frame,
)
from app.pipeline.handoff import Hop, drive
from app.pipeline.keypoints import apply_keypoints, people_to_pose
from app.pipeline.options import EstimateOptions
from app.pipeline.plan import (
    DetectorLike,
    FrameOptions,
    FramePlan,
    frame_options,
    plan_frame,
    plan_image,
)
from app.pipeline.result_json import result_to_dict
from app.pipeline.schedule import FrameScheduler, Origin, background_executor, prestart

if TYPE_CHECKING:
    from app.detection.detector import InferenceOutputs
    from app.detection.pose import PoseCrops

log = logging.getLogger("mohe")

#: Frames up to this many pixels (3840x2160) are "ordinary": bounded by the admission
#: slots alone (inference workers + 1 of them), they are admitted beside a large frame being
#: decoded instead of after it. The decoded pixels in flight are so at most MOHE_MAX_PIXELS
#: of large frames plus one ordinary frame per other slot.
ORDINARY_FRAME_PX = 3840 * 2160


class TrackerLike(Protocol):
    """Per-stream smoothing seam: fills track_id / track_height_m of each result."""

    def update(self, result: FrameResult) -> FrameResult: ...


def default_tracker(profile: CameraProfile) -> TrackerLike:
    """A fresh per-stream height tracker, weighting frames by this camera's height."""
    from app.pipeline.track import FrameTracker
    from app.tracking.tracker import DEFAULT_CAMERA_HEIGHT_M

    pose = profile.geometry().pose
    return FrameTracker(camera_height_m=pose.height_m if pose else DEFAULT_CAMERA_HEIGHT_M)


@dataclass(frozen=True, eq=False)
class Measured:
    """One frame through the service: the result, its JSON body and, when asked, the
    annotated JPEG."""

    result: FrameResult
    body: dict[str, Any]
    jpeg: bytes | None = None
    #: The stream the frame belongs to (a /stream connection, a pulled source), None for a
    #: lone frame.
    stream: str | None = None


@dataclass(frozen=True, eq=False)
class PoseJob:
    """A frame between the pose stages: its result so far, the rows (P,) pose runs on and
    their crops, and the time the crops took, ms."""

    result: FrameResult
    rows: npt.NDArray[np.int64]
    crops: PoseCrops
    prepare_ms: float


#: Told of every measured frame of a registered camera, on the thread that measured it:
#: keep it quick and thread-safe (hand work to your own queue or loop).
ResultListener = Callable[[CameraEntry, Measured], None]


def _check_bgr(bgr: npt.NDArray[np.uint8]) -> None:
    if bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.dtype != np.uint8:
        raise ImageError(f"a frame must be BGR (H, W, 3) uint8, got {bgr.dtype} "
                         f"{tuple(bgr.shape)}")


class FrameService:
    """The frames of the registry's cameras, on the sessions' lanes; see the module
    docstring."""

    def __init__(
        self, settings: Settings, registry: CameraRegistry, sessions: DetectorSessions,
        lanes: InferenceLanes, metrics: Metrics,
    ) -> None:
        self.settings = settings
        self.registry = registry
        self.sessions = sessions
        self.lanes = lanes
        self.metrics = metrics
        #: Frames decoded or in the detector at once (inference workers + 1): bounds the
        #: decoded pixels held in memory whatever the number of requests, streams and
        #: sources. Client frames go first; pulled source frames hold at most
        #: max(1, inference workers - 1) of them.
        self.admission = FrameScheduler(settings.inference_workers + 1)
        #: Decoded pixels of large frames in flight, at most MOHE_MAX_PIXELS: one 50 MP
        #: frame at a time. Frames of at most ORDINARY_FRAME_PX are bounded by their number
        #: alone, so they never queue behind a large frame's decode (`run_async`).
        self.pixels = PixelBudget(settings.max_pixels)
        self.limits = FrameLimits(
            settings.max_pixels, settings.max_work_px, settings.exif_orientation
        )
        self._listeners: list[ResultListener] = []
        #: The threads that decode, prepare and finish frames (`run_async`): one per frame
        #: admitted at once, so a frame never waits for one.
        self.workers = ThreadPoolExecutor(max_workers=settings.inference_workers + 1,
                                          thread_name_prefix="mohe-frame")
        if settings.background_nice:
            # Every thread of the clients' pools now, at the service's priority: frames on
            # the lower-priority threads below hand work on to them.
            prestart(self.workers, settings.inference_workers + 1)
            prestart(lanes.executor, settings.inference_workers)
        #: Where pulled source frames run instead (one thread each per source slot): at
        #: MOHE_BACKGROUND_NICE steps below the service, so a client's frame gets the CPU
        #: first (0: the same threads as clients' frames).
        nice, source_slots = settings.background_nice, self.admission.source_slots
        self.source_workers = (background_executor(source_slots, "mohe-frame-source", nice)
                               if nice else self.workers)
        self.source_executor = (background_executor(source_slots, "mohe-infer-source", nice)
                                if nice else lanes.executor)
        #: Where a frame over ORDINARY_FRAME_PX is decoded, prepared and finished: the same
        #: lower priority, so a 50 MP upload's second of decoding takes the cores ordinary
        #: frames leave, not theirs (its detector run is an ordinary one's, on the lanes).
        self.large_workers = (background_executor(self.admission.slots, "mohe-frame-large",
                                                  nice) if nice else self.workers)

    def close(self) -> None:
        """Stop the frame threads (frames in flight are cancelled)."""
        self.workers.shutdown(wait=False, cancel_futures=True)
        if self.source_workers is not self.workers:
            self.source_workers.shutdown(wait=False, cancel_futures=True)
        if self.source_executor is not self.lanes.executor:
            self.source_executor.shutdown(wait=False, cancel_futures=True)
        if self.large_workers is not self.workers:
            self.large_workers.shutdown(wait=False, cancel_futures=True)

    def add_listener(self, listener: ResultListener) -> None:
        """Call ``listener(entry, measured)`` after every frame of a registered camera."""
        self._listeners.append(listener)

    def warm_up(self) -> None:
        """One frame per camera at its own frame size and input mode (the guided band is
        computed here, once per camera)."""
        for entry in list(self.registry.cameras.values()):
            if entry.profile is None:
                continue
            width, height = entry.profile.image_size
            blank = np.zeros((height, width, 3), np.uint8)
            detector = self.registry.detector_for(entry)
            run_frame(blank, plan_image(blank, entry.profile, detector, EstimateOptions()),
                      detector)

    # -- planning -------------------------------------------------------------------------

    def check(self, entry: CameraEntry, options: EstimateOptions | FrameOptions) -> FrameOptions:
        """The options settled for this camera (`frame_options`): refused (422) when the
        camera cannot serve them, before the body is read. Options already settled for the
        camera's current profile are returned as they are."""
        assert entry.profile is not None
        class_names = self.registry.detector_for(entry).class_names
        if isinstance(options, FrameOptions):
            if options.serves(entry.profile, class_names):
                return options
            options = options.request
        settled = frame_options(entry.profile, options, class_names)
        if settled.people == "keypoints" and not self.sessions.pose_loaded:
            model = pose_model_path(self.settings)
            if not model.is_file():
                raise InvalidOption(  # the fix first: a /stream close keeps 120 characters
                    f"people 'keypoints' needs the pose model {POSE_MODEL}, which is missing: "
                    f"run `mohe models fetch` (or `make model`); allowed now: box (looked for "
                    f"{model})"
                )
        return settled

    def admit(
        self, header: ImageHeader, entry: CameraEntry,
        options: EstimateOptions | FrameOptions, *, reducible: bool = False,
    ) -> FramePlan:
        """The frame's plan, or its refusal from the header alone (`app.pipeline.admit`): an
        option the camera cannot serve, too small, too many pixels, an EXIF rotation,
        another aspect ratio, more detector work than MOHE_MAX_WORK_MPX. Budget refusals
        count in mohe_limit_refusals_total. ``reducible``: a JPEG may be decoded at the
        size its fixed-mode input needs."""
        settled = self.check(entry, options)
        try:
            return admit(header, settled, self.registry.detector_for(entry), self.limits,
                         reducible=reducible)
        except PayloadTooLarge as exc:
            self.metrics.limit_refusals.labels(exc.code).inc()
            raise

    def admit_frame(
        self, bgr: npt.NDArray[np.uint8], entry: CameraEntry,
        options: EstimateOptions | FrameOptions,
    ) -> FramePlan:
        """`admit` for a frame already decoded (a pulled source's): the same limits as an
        upload of that size, from its shape alone. (`run`, the CLI's and eval's path,
        measures the arrays its operator gives it as they are.)"""
        _check_bgr(bgr)
        return self.admit(ImageHeader("frame", int(bgr.shape[1]), int(bgr.shape[0])), entry,
                          options)

    def plan(
        self, image: bytes | npt.NDArray[np.uint8], entry: CameraEntry,
        options: EstimateOptions | FrameOptions, *, annotate: bool = False,
        limit_arrays: bool = True,
    ) -> FramePlan:
        """The plan of one frame, decided once, before any pixel is decoded: encoded bytes
        are admitted from their header (a JPEG decoded down to its fixed-mode input size
        when nothing of this request looks at full-resolution pixels: no annotated frame,
        people from boxes); a decoded frame from its shape, within the upload limits
        unless ``limit_arrays`` is False."""
        if isinstance(image, np.ndarray):
            if limit_arrays:
                return self.admit_frame(image, entry, options)
            _check_bgr(image)
            height, width = image.shape[:2]
            return plan_frame(self.check(entry, options), self.registry.detector_for(entry),
                              int(width), int(height))
        settled = self.check(entry, options)
        return self.admit(read_header(image), entry, settled,
                          reducible=not annotate and settled.people == "box")

    # -- running --------------------------------------------------------------------------

    def run(
        self,
        image: bytes | npt.NDArray[np.uint8],
        camera: Camera = None,
        options: EstimateOptions | FrameOptions | None = None,
        *,
        tracker: TrackerLike | None = None,
        annotate: bool = False,
        stream: str | None = None,
    ) -> Measured:
        """Measure one frame here and now, on this thread: encoded bytes (size checked from
        the header) or a BGR array (H, W, 3) uint8, through the stages of `run_async`.
        Registered cameras count it and tell the listeners (``stream``: the name of the
        stream it belongs to, if any)."""
        entry = self.registry.resolve(camera)
        plan = self.plan(image, entry, options or EstimateOptions(), annotate=annotate,
                         limit_arrays=False)
        stages = self._stages(image, entry, plan, tracker=tracker, annotate=annotate,
                              stream=stream)
        value: Any = None
        try:
            while True:
                _, hop = stages.send(value)
                value = hop()
        except StopIteration as done:
            measured: Measured = done.value
            return measured
        finally:
            stages.close()

    def measure_boxes(
        self,
        detections: Detections,
        camera: Camera,
        options: EstimateOptions | None = None,
        *,
        width: int,
        height: int,
    ) -> FrameResult:
        """Heights of given boxes (no detector): ``detections`` in pixels of a ``width`` ×
        ``height`` frame of this camera (labelled boxes, riders in eval)."""
        entry = self.registry.resolve(camera)
        assert entry.profile is not None
        start = time.perf_counter()
        result = measure(
            detections, entry.profile, options or EstimateOptions(), width=width, height=height
        )
        result.timings_ms["total"] = (time.perf_counter() - start) * 1000.0
        return result

    async def run_async(
        self,
        data: bytes | npt.NDArray[np.uint8],
        entry: CameraEntry,
        options: EstimateOptions | FrameOptions,
        *,
        tracker: TrackerLike | None = None,
        annotate: bool = False,
        tiles: bool = False,
        origin: Origin = "client",
        stream: str | None = None,
        plan: FramePlan | None = None,
    ) -> Measured:
        """The service's path for encoded bytes (or a decoded BGR frame, from a pulled
        source): planned and admitted from the header (`plan`), then in three hops:
        decoding and the detector's pre-processing on a frame thread, the session runs
        alone on the inference executor, post-processing, HE-Net and drawing on a frame
        thread again. Under load the executor so runs sessions back to back while other
        frames are prepared and finished. With people=keypoints, MoveNet follows in the
        same three hops (crops on a frame thread, its session runs on the inference
        executor, the people re-measured on a frame thread). The threads hand the frame
        on to each other (`app.pipeline.handoff.drive`): the event loop hands it off once
        and gets its result once. A cancelled caller (a client gone) stops the frame at
        its next hop, and only once that hop has ended, so the slot and the pixel budget
        are held as long as the frame's pixels exist. ``tiles`` draws the detector's
        high-resolution inputs when annotating. ``origin`` says who waits for the frame: a
        ``client`` (a request, a stream) is admitted before the ``source`` frames waiting
        (`FrameScheduler`). ``stream``: the name of the stream the frame belongs to, told
        to the listeners. ``plan``: the frame's plan when it was already admitted
        (`admit_frame`, for the same camera entry), not made again."""
        if plan is None or plan.profile is not entry.profile:
            plan = await self._plan_async(data, entry, options, annotate=annotate)
        pixels = plan.width * plan.height
        if not isinstance(data, np.ndarray) and (pixels >= PEAK_FRAME_PX or len(data) >= 1 << 20):
            note_peak()  # trimmed (at the next tick) once this frame is freed
        stages = self._stages(data, entry, plan, tracker=tracker, annotate=annotate,
                              tiles=tiles, stream=stream, origin=origin)
        # A large frame waits for the pixel budget before it takes an admission slot: while
        # one decodes, the others wait without holding the slots ordinary frames need.
        pixel_hold = (self.pixels.hold(pixels) if pixels > ORDINARY_FRAME_PX
                      else contextlib.nullcontext())
        async with pixel_hold, self.admission.slot(origin), self.lanes.admitted():
            try:
                return await drive(stages)
            finally:
                stages.close()  # drive returns once no thread runs them: a no-op then

    async def _plan_async(
        self, data: bytes | npt.NDArray[np.uint8], entry: CameraEntry,
        options: EstimateOptions | FrameOptions, *, annotate: bool,
    ) -> FramePlan:
        """`plan`, on a worker thread for a frame not of its camera's own size: a size not
        planned before costs its guided band (tens of ms, more for larger frames), which
        must not hold the event loop. Frames of the camera's size plan at once (cached)."""
        if isinstance(data, np.ndarray):
            size = (int(data.shape[1]), int(data.shape[0])) if data.ndim >= 2 else None
        else:
            header = read_header(data)
            size = (header.width, header.height)
        assert entry.profile is not None
        if size == tuple(entry.profile.image_size):
            return self.plan(data, entry, options, annotate=annotate)
        if size is not None and size[0] * size[1] > ORDINARY_FRAME_PX:
            # A large frame's planning is large-frame work: on its lower-priority threads.
            return await asyncio.get_running_loop().run_in_executor(
                self.large_workers, functools.partial(self.plan, data, entry, options,
                                                      annotate=annotate))
        return await asyncio.to_thread(self.plan, data, entry, options, annotate=annotate)

    def _stages(
        self, image: bytes | npt.NDArray[np.uint8], entry: CameraEntry, plan: FramePlan, *,
        tracker: TrackerLike | None, annotate: bool, tiles: bool = False,
        stream: str | None = None, origin: Origin = "client",
    ) -> Generator[Hop, Any, Measured]:
        """The one sequence of a planned frame's stages, as hops: each yields (executor,
        work) and is sent the work's result; ``workers`` are the frame threads
        (`run_async`), the inference executor the one the sessions run on, both the
        lower-priority ones for a pulled source's frame (``origin`` ``source``), whose
        session run never takes the lone lane a client's frame would wait for; a frame
        over ORDINARY_FRAME_PX has lower-priority frame threads too. `run` does every hop
        on the caller's thread."""
        detector = self.registry.detector_for(entry)
        background = origin == "source"
        executor = self.source_executor if background else self.lanes.executor
        workers = (self.source_workers if background else self.large_workers
                   if plan.width * plan.height > ORDINARY_FRAME_PX else self.workers)
        start = time.perf_counter()

        def prepare() -> FrameJob:
            bgr, decode_ms, reduced = self._decode(image, plan.reduce_to)
            return prepare_frame(bgr, plan, detector, decode_ms=decode_ms, reduced=reduced)

        def detected(outputs: InferenceOutputs) -> tuple[FrameResult, PoseJob | None]:
            result = finish_frame(job, detector, outputs)
            return result, self._pose_prepare(result) if plan.options.people == "keypoints" \
                else None

        job: FrameJob = yield workers, prepare
        outputs = yield executor, functools.partial(self._infer, job, detector, entry,
                                                    background=background)
        result, pose_job = yield workers, functools.partial(detected, outputs)
        if pose_job is not None:
            # No people, no session run: the executor is not queued for nothing.
            keypoints, infer_ms = ((yield executor, functools.partial(
                self._pose_infer, pose_job, entry)) if pose_job.rows.size
                else (np.zeros((0, 17, 3)), 0.0))
            result = yield workers, functools.partial(
                apply_keypoints, pose_job.result, plan.options, pose_job.rows, keypoints,
                pose_ms=pose_job.prepare_ms + infer_ms,
            )
        measured: Measured = yield workers, functools.partial(
            self._finish, entry, result, start, tracker=tracker, annotate=annotate,
            tiles=tiles, stream=stream,
        )
        return measured

    def _decode(
        self, image: bytes | npt.NDArray[np.uint8], reduce_to: tuple[int, int] | None = None
    ) -> tuple[npt.NDArray[np.uint8], float, tuple[float, int, int] | None]:
        """(BGR frame, decode ms, reduced): ``reduced`` = (scale, stored width, stored
        height) when a JPEG was decoded at reduced size because ``reduce_to`` (w, h) px
        cover all the input mode looks at, else None."""
        if isinstance(image, np.ndarray):
            return image, 0.0, None
        start = time.perf_counter()
        frame = decode_image(image, max_pixels=self.settings.max_pixels, reduce_to=reduce_to)
        return frame.bgr, (time.perf_counter() - start) * 1000.0, frame.reduced

    def _infer(self, job: FrameJob, detector: DetectorLike, entry: CameraEntry, *,
               background: bool = False) -> InferenceOutputs:
        """The session run on its lane (`InferenceLanes.run`), a failure counted in
        mohe_inference_failures_total."""
        try:
            return self.lanes.run(job, detector, background=background)
        except InferenceFailed:
            self.metrics.failures.labels(entry.id).inc()
            raise

    def _pose_prepare(self, result: FrameResult) -> PoseJob:
        """Pose stage 1 (a worker thread): the plausible people's boxes cut out for MoveNet."""
        start = time.perf_counter()
        rows = people_to_pose(result)
        pose = self.sessions.pose()
        assert result.image_bgr is not None, "the pipeline keeps the frame it decoded"
        crops = pose.crop(result.image_bgr, result.detections.xyxy[rows])
        return PoseJob(result, rows, crops, (time.perf_counter() - start) * 1000.0)

    def _pose_infer(self, job: PoseJob, entry: CameraEntry) -> tuple[F64, float]:
        """Pose stage 2 (the inference executor): MoveNet's session runs alone. Returns the
        keypoints (P, 17, 3) x px, y px, score and the time, ms."""
        start = time.perf_counter()
        try:
            keypoints = job.crops.to_frame(self.sessions.pose().infer(job.crops))
        except Exception as exc:
            self.metrics.failures.labels(entry.id).inc()
            raise InferenceFailed(
                f"pose model failed on this frame: {type(exc).__name__}: {exc}"
            ) from exc
        return keypoints, (time.perf_counter() - start) * 1000.0

    def _finish(
        self, entry: CameraEntry, result: FrameResult, start: float, *,
        tracker: TrackerLike | None, annotate: bool, tiles: bool = False,
        stream: str | None = None,
    ) -> Measured:
        if tracker is not None:
            result = tracker.update(result)
        jpeg = None
        if annotate:
            from app.pipeline.annotate import draw_result, encode_jpeg

            jpeg = encode_jpeg(draw_result(result, tiles=tiles))
        result.timings_ms["total"] = (time.perf_counter() - start) * 1000.0
        body = result_to_dict(result, model=entry.model_name or "")
        if cap_objects(body, self.settings.max_objects):
            self.metrics.limit_refusals.labels("objects").inc()
        measured = Measured(result, body, jpeg, stream)
        if self.registry.is_current(entry):
            self._count(entry, measured)
        return measured

    def _count(self, entry: CameraEntry, measured: Measured) -> None:
        """Update the camera's counters and Prometheus series; tell the listeners."""
        result = measured.result
        entry.record(measured.body)
        m = self.metrics
        m.frames.labels(entry.id).inc()
        m.frame_seconds.labels(entry.id).observe(result.timings_ms.get("total", 0.0) / 1000.0)
        for stage, ms in result.timings_ms.items():
            m.stage_seconds.labels(stage).observe(ms / 1000.0)
        m.inference_seconds.labels(entry.model_name or "").observe(
            result.timings_ms.get("inference", 0.0) / 1000.0
        )
        measured_mask = np.isfinite(result.heights.height_m)
        if measured_mask.any():
            labels = np.asarray(result.detections.labels, dtype=object)[measured_mask]
            names, counts = np.unique(labels.astype(str), return_counts=True)
            for name, count in zip(names.tolist(), counts.tolist(), strict=True):
                m.objects.labels(entry.id, name).inc(count)
            heights = result.heights.height_m[measured_mask].tolist()
            for name, height in zip(labels.tolist(), heights, strict=True):
                m.object_height.labels(entry.id, str(name)).observe(height)
        for listener in self._listeners:
            try:
                listener(entry, measured)
            except Exception:
                log.exception("result listener %r failed on camera %s", listener, entry.id)

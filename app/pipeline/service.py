"""The measuring service: the one orchestration of cameras, detector sessions and frames.

Everything that measures goes through `MeasureService`: the HTTP routes, ``/stream``,
``mohe estimate``, ``mohe eval`` and the benchmarks. It owns

* the cameras: profiles loaded (and reloaded) from the calibrations folder, each with its
  counters and latest result; a profile file or object can also be measured ad hoc;
* the detector sessions: one per distinct (model, input size), shared by the cameras, with
  a second, fewer-threads session of the same model for runs while other frames are
  admitted (``shared_threads``; a lone frame keeps every thread);
* the frame path: bytes or a BGR array → plan (`app.pipeline.plan`, once, from the header
  or the array's shape) → decode → detect → measure → FrameResult, one sequence of stages
  (``_stages``) driven by ``run`` (synchronous, on the caller's thread, for the CLI and
  eval) and ``run_async`` (the service's path: frames refused from their header when they
  would cost too much, then admitted up to ``inference_workers + 1`` at once and
  MOHE_MAX_PIXELS decoded pixels, decoding on a worker thread, the detector on the
  inference executor);
* the pose session (people=keypoints): MoveNet, loaded once on first use and shared, run
  on the plausible person boxes only, its session runs on the inference executor too;
* listeners: callables told of every measured frame of a registered camera.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import AsyncIterator, Callable, Generator
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol

import numpy as np
import numpy.typing as npt

from app.camera.profile import CameraProfile
from app.camera.store import load_profile
from app.core.config import Settings
from app.core.errors import (
    CameraUnavailable,
    ImageError,
    InferenceFailed,
    InvalidOption,
    MoheError,
    NotReady,
    PayloadTooLarge,
    UnknownCamera,
    validation_detail,
)
from app.core.inflight import PixelBudget, run_to_completion
from app.core.memory import PEAK_FRAME_PX, note_peak
from app.core.metrics import Metrics
from app.core.paths import POSE_MODEL, package_model_path, resolve_model
from app.core.types import F64
from app.detection.types import Detections
from app.pipeline.admit import FrameLimits, admit, cap_objects
from app.pipeline.decode import ImageHeader, decode_image, read_header
from app.pipeline.estimate import (
    FrameJob,
    FrameResult,
    finish_frame,
    infer_frame,
    measure,
    prepare_frame,
    run_frame,
)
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
from app.pipeline.schedule import FrameScheduler, Origin

if TYPE_CHECKING:
    from app.detection.detector import InferenceOutputs
    from app.detection.pose import PoseCrops, PoseEstimator

log = logging.getLogger("mohe")


_FPS_WINDOW_S = 10.0


class TrackerLike(Protocol):
    """Per-stream smoothing seam: fills track_id / track_height_m of each result."""

    def update(self, result: FrameResult) -> FrameResult: ...


class DetectorSpec(NamedTuple):
    """One detector session: the model file and, for dynamic models, the fixed-mode size."""

    model: Path
    input_size: int | None = None


def detector_spec(profile: CameraProfile, default_model: Path) -> DetectorSpec:
    """The session a camera uses: its profile's model (or the default) and input size.

    A model given by name (``centernet``) is the provisioned one beside the default model.
    """

    options = profile.detector
    model = (
        resolve_model(options.model, default_model.parent.parent)
        if options is not None and options.model else default_model
    )
    return DetectorSpec(model, options.input_size if options is not None else None)


#: Builds the detector for a spec; tests swap in stand-ins (a slow one, a failing one).
DetectorLoader = Callable[[DetectorSpec, Settings], DetectorLike]


def load_detector(spec: DetectorSpec, settings: Settings) -> DetectorLike:
    """The real ONNX Runtime detector for a spec (the default loader)."""
    from app.detection.detector import Detector

    if not spec.model.is_file():
        raise FileNotFoundError(
            f"detector model {str(spec.model)!r} not found (MOHE_MODEL); run `make model` "
            "or `mohe models fetch` to provision the embedded NanoDet model"
        )
    return Detector.from_path(
        spec.model, input_size=spec.input_size, intra_op_threads=settings.threads,
        shared_threads=shared_threads(settings), providers=settings.providers or None,
    )


def shared_threads(settings: Settings) -> int | None:
    """Intra-op threads of a detector run that shares the CPU with other frames' runs:
    the lone run's threads (MOHE_THREADS, else one per core) split between the
    MOHE_INFERENCE_WORKERS that can run at once, at least one; None with one worker (runs
    never overlap). Measured on two cores (INT8, guided, 1280x720 inputs, session runs
    only): one after the other on two threads 21-22 frames/s, two at once on one thread
    each 28-30; a lone frame keeps its two threads, 43 ms instead of 63."""
    if settings.inference_workers <= 1:
        return None
    lone = settings.threads or os.cpu_count() or 1
    return max(1, lone // settings.inference_workers)


#: The provisioned pose model people=keypoints runs (``HOME/models/NAME/NAME.onnx``).


def pose_model_path(settings: Settings) -> Path:
    """Where `mohe models fetch` puts the pose model under MOHE_HOME."""

    return package_model_path(POSE_MODEL, settings.home / "models")


def default_tracker(profile: CameraProfile) -> TrackerLike:
    """A fresh per-stream height tracker, weighting frames by this camera's height."""
    from app.pipeline.track import FrameTracker
    from app.tracking.tracker import DEFAULT_CAMERA_HEIGHT_M

    pose = profile.geometry().pose
    return FrameTracker(camera_height_m=pose.height_m if pose else DEFAULT_CAMERA_HEIGHT_M)


@dataclass
class CameraEntry:
    """One camera: its profile (or why it failed to load) and its live counters."""

    id: str
    path: Path | None
    profile: CameraProfile | None = None
    error: str | None = None
    detector: DetectorSpec | None = None
    frames_processed: int = 0
    frames_dropped: int = 0
    latest: dict[str, Any] | None = None
    #: Served from the calibrations folder (set by the service), not an ad-hoc profile.
    registered: bool = False
    _stamps: deque[float] = field(default_factory=lambda: deque(maxlen=512))

    @property
    def status(self) -> str:
        return "ready" if self.profile is not None else "error"

    @property
    def model_name(self) -> str | None:
        """The detector model's name (its file stem)."""
        return self.detector.model.stem if self.detector is not None else None

    def record(self, body: dict[str, Any]) -> None:
        """Count a processed frame and keep its response body as the latest result."""
        self.frames_processed += 1
        self.latest = body
        self._stamps.append(time.monotonic())

    def fps_recent(self) -> float:
        """Frames per second over the last 10 s."""
        now = time.monotonic()
        recent = [t for t in self._stamps if now - t <= _FPS_WINDOW_S]
        if len(recent) < 2:
            return 0.0
        span = max(now - recent[0], 1e-6)
        return round(len(recent) / span, 2)


def _load_error(exc: Exception) -> str:
    """A profile's load failure in one line: the field and the reason, no doc links."""
    from pydantic import ValidationError

    if isinstance(exc, ValidationError):
        return validation_detail(exc)
    return f"{type(exc).__name__}: {exc}"


class DetectorRefused(MoheError):
    """A profile's detector that may not or cannot be loaded (422); the detail names the
    field."""

    status = 422
    code = "invalid_profile"


class SessionLimit(MoheError):
    """One more distinct detector session would be over MOHE_MAX_SESSIONS (409)."""

    status = 409
    code = "session_limit"


def _session_error(exc: Exception) -> str:
    """Why a camera's detector session is not there, in one line (at most 300 characters)."""
    text = exc.detail if isinstance(exc, MoheError) else f"{type(exc).__name__}: {exc}"
    text = " ".join(text.split())
    return text if len(text) <= 300 else text[:299] + "…"


def _describe_specs(specs: set[DetectorSpec]) -> str:
    return ", ".join(sorted(f"{s.model.stem}@{s.input_size or 'default'}" for s in specs))


def load_entry(path: Path, *, strict: bool = False) -> CameraEntry:
    """One profile file as a camera entry; a bad file gives an entry in error.

    With ``strict`` a bad file raises ValueError instead (MOHE_STRICT=1).
    """
    entry = CameraEntry(id=path.stem, path=path)
    try:
        entry.profile = load_profile(path)
        entry.profile.geometry()
    except Exception as exc:
        if strict:
            raise ValueError(f"camera profile {path} is invalid: {_load_error(exc)}") from exc
        entry.error = _load_error(exc)
    return entry


@dataclass(frozen=True)
class LoadReport:
    """What a (re)load of the calibrations folder found."""

    cameras: tuple[str, ...]
    errors: dict[str, str]
    added: tuple[str, ...] = ()
    changed: tuple[str, ...] = ()
    removed: tuple[str, ...] = ()

    def summary(self) -> str:
        """E.g. ``4 cameras, 1 in error: gate: ground.mount.height_m: …``."""
        n = len(self.cameras)
        text = f"{n} camera{'s' if n != 1 else ''}"
        if self.errors:
            details = "; ".join(f"{name}: {why}" for name, why in sorted(self.errors.items()))
            text += f", {len(self.errors)} in error: {details}"
        return text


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


#: One hop of a frame's stages: where it runs (None: a worker thread) and the work.
_Hop = tuple[Executor | None, Callable[[], Any]]


def _check_bgr(bgr: npt.NDArray[np.uint8]) -> None:
    if bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.dtype != np.uint8:
        raise ImageError(f"a frame must be BGR (H, W, 3) uint8, got {bgr.dtype} "
                         f"{tuple(bgr.shape)}")


#: Told of every measured frame of a registered camera, on the thread that measured it:
#: keep it quick and thread-safe (hand work to your own queue or loop).
ResultListener = Callable[[CameraEntry, Measured], None]

Camera = str | Path | CameraProfile | CameraEntry | None


class MeasureService:
    """Cameras, detector sessions and the frame path; see the module docstring.

    ``loader`` builds a detector per spec (tests pass stand-ins); ``tracker_factory``
    makes the per-stream tracker (`new_tracker`).
    """

    def __init__(
        self,
        settings: Settings,
        *,
        loader: DetectorLoader = load_detector,
        tracker_factory: Callable[[CameraProfile], TrackerLike] = default_tracker,
        metrics: Metrics | None = None,
    ) -> None:
        self.settings = settings
        self.loader = loader
        self.tracker_factory = tracker_factory
        self.metrics = metrics or Metrics()
        self.cameras: dict[str, CameraEntry] = {}
        self.detectors: dict[DetectorSpec, DetectorLike] = {}
        self.default_camera: str | None = None
        self.ready = False
        self.executor = ThreadPoolExecutor(
            max_workers=settings.inference_workers, thread_name_prefix="mohe-infer"
        )
        #: Frames decoded or in the detector at once (inference workers + 1): bounds the
        #: decoded pixels held in memory whatever the number of requests, streams and
        #: sources. Client frames go first; pulled source frames hold at most
        #: max(1, inference workers - 1) of them.
        self.admission = FrameScheduler(settings.inference_workers + 1)
        #: Decoded pixels in flight, at most MOHE_MAX_PIXELS: one 50 MP frame at a time.
        self.pixels = PixelBudget(settings.max_pixels)
        self.limits = FrameLimits(
            settings.max_pixels, settings.max_work_px, settings.exif_orientation
        )
        self._listeners: list[ResultListener] = []
        self._pose: PoseEstimator | None = None
        self._pose_lock = threading.Lock()
        #: Held while a detector session loads or the session cache changes.
        self._loading = threading.Lock()
        #: Which detector session a frame's run takes (``_infer``): frames admitted now (from
        #: admission to answer), and the runs going on on the lone-frame (every thread) and
        #: the shared session.
        self._lanes = threading.Condition()
        self._admitted = 0
        self._alone_running = False
        self._shared_running = 0

    # -- cameras --------------------------------------------------------------------------

    def load(self) -> LoadReport:
        """Load every ``*.json`` profile of the calibrations folder and their detectors.

        Raises on a missing folder or default model (MOHE_MODEL), and on a bad profile with
        MOHE_STRICT=1, so a server refuses to start with one clear line. A profile naming a
        model of its own that does not load leaves that camera in error; the rest start.
        """
        report = self._reload(startup=True)
        wanted = self.settings.default_camera
        if wanted is not None:
            self.lookup(wanted)
            self.default_camera = wanted
        elif len(self.cameras) == 1:
            self.default_camera = next(iter(self.cameras))
        return report

    def reload(self) -> LoadReport:
        """Read the calibrations folder again: new files are added, changed ones replaced
        (counters kept), removed ones dropped; files whose profile compares equal to the
        running one leave their camera untouched. A file that no longer loads (or whose
        detector session does not) keeps the camera's previous profile running and reports
        the error; a new camera in that state is in error. Sessions no camera uses any more
        are freed.

        The slow parts (reading, validating, loading sessions) run here, on the caller's
        thread; the cameras and sessions then change in one step each, so readers on other
        threads see the registry before or after, never half-way. Call it from one writer at
        a time (the service's API serialises every write and reload)."""
        return self._reload(startup=False)

    def _reload(self, *, startup: bool) -> LoadReport:
        folder = self.settings.calibrations
        if not folder.is_dir():
            raise FileNotFoundError(f"MOHE_CALIBRATIONS={str(folder)!r} is not a folder")
        found = {p.stem: p for p in sorted(folder.glob("*.json"))}
        current = self.cameras
        cameras: dict[str, CameraEntry] = {}
        added, changed, errors = [], [], {}
        # Sessions the running cameras keep first, so a new profile cannot push them out.
        planned: set[DetectorSpec] = set()
        for camera_id in sorted(found, key=lambda c: (c not in current, c)):
            path, old = found[camera_id], current.get(camera_id)
            fresh = load_entry(path, strict=self.settings.strict)
            fresh.registered = True
            if fresh.profile is not None:
                if old is not None and old.profile == fresh.profile and old.error is None:
                    cameras[camera_id] = old  # unchanged: same entry, source, counters
                    if old.detector is not None:
                        planned.add(old.detector)
                    continue
                try:
                    fresh.detector = self._spec(fresh.profile)
                    self._reserve(fresh.detector, planned)
                    self._session(fresh.detector)
                    planned.add(fresh.detector)
                except Exception as exc:
                    if startup and fresh.detector is not None and \
                            fresh.detector.model == self.settings.model:
                        raise  # the service's own model: nothing could be measured
                    if self.settings.strict:
                        raise ValueError(f"camera profile {path} is invalid: "
                                         f"{_load_error(exc)}") from exc
                    fresh.profile, fresh.detector = None, None
                    fresh.error = _session_error(exc)
            if fresh.error is not None:
                errors[camera_id] = fresh.error
                log.warning("camera %s: %s", camera_id, fresh.error)
                if old is not None and old.profile is not None:
                    cameras[camera_id] = old  # keep serving the last good profile
                    if old.detector is not None:
                        planned.add(old.detector)
                    continue
                if old is not None and old.error == fresh.error:
                    cameras[camera_id] = old
                    continue
            if old is None:
                added.append(camera_id)
            else:
                changed.append(camera_id)
                fresh.frames_processed, fresh.frames_dropped = (
                    old.frames_processed, old.frames_dropped
                )
                fresh.latest, fresh._stamps = old.latest, old._stamps
            cameras[camera_id] = fresh
        removed = [c for c in current if c not in found]
        self._swap({c: cameras[c] for c in found})
        return LoadReport(
            cameras=tuple(found), errors=errors, added=tuple(added), changed=tuple(changed),
            removed=tuple(removed),
        )

    def _swap(self, cameras: dict[str, CameraEntry]) -> None:
        """Serve ``cameras`` from now on (one assignment) and free the sessions none uses."""
        previous, self.cameras = self.cameras, cameras
        for camera_id, entry in cameras.items():
            self.metrics.camera_up.labels(camera_id).set(1 if entry.profile is not None else 0)
        for camera_id in previous:
            if camera_id not in cameras:
                self.metrics.camera_up.remove(camera_id)
                if self.default_camera == camera_id:
                    self.default_camera = None
        self.free_sessions()

    def install(self, entry: CameraEntry) -> None:
        """Register (or replace) a camera, loading its detector session if new."""
        if entry.profile is not None:
            entry.detector = self._spec(entry.profile)
            self._session(entry.detector)
        entry.registered = True
        self._swap({**self.cameras, entry.id: entry})

    def remove(self, camera_id: str) -> CameraEntry:
        """Unregister a camera (its detector session is freed when no other camera uses it)."""
        entry = self.lookup(camera_id)
        self._swap({c: e for c, e in self.cameras.items() if c != camera_id})
        return entry

    def lookup(self, camera_id: str | None) -> CameraEntry:
        """The entry for ``camera_id`` (or the default camera), whatever its status; 404 else."""
        wanted = camera_id or self.default_camera
        known = ", ".join(sorted(self.cameras)) or "(none loaded)"
        if wanted is None:
            raise UnknownCamera(
                f"no camera given and no default camera (MOHE_DEFAULT_CAMERA); name one of {known}"
            )
        entry = self.cameras.get(wanted)
        if entry is None:
            shown = wanted if len(wanted) <= 64 else wanted[:64] + "…"
            raise UnknownCamera(f"unknown camera {shown!r}; known: {known}")
        return entry

    def camera(self, camera_id: str | None) -> CameraEntry:
        """The entry that serves ``camera_id``: 503 not ready or in error, 404 unknown."""
        if not self.ready:
            raise NotReady("the service is still loading profiles and detector sessions")
        entry = self.lookup(camera_id)
        if entry.profile is None:
            raise CameraUnavailable(f"camera {entry.id!r} failed to load: {entry.error}")
        return entry

    def resolve(self, camera: Camera) -> CameraEntry:
        """A registered camera by id (or the default), or an ad-hoc one from a profile file
        path or a profile object (not registered: no counters, no listeners)."""
        if isinstance(camera, CameraEntry):
            return camera
        if isinstance(camera, CameraProfile):
            entry = CameraEntry(id=camera.id or "adhoc", path=None, profile=camera)
        elif isinstance(camera, Path) or (
            isinstance(camera, str) and camera not in self.cameras and camera.endswith(".json")
        ):
            path = Path(camera)
            if not path.is_file():
                raise UnknownCamera(f"no camera profile file at {str(path)!r}")
            entry = load_entry(path)
            if entry.profile is None:
                raise CameraUnavailable(f"camera profile {path} is invalid: {entry.error}")
        else:
            entry = self.lookup(camera)
            if entry.profile is None:
                raise CameraUnavailable(f"camera {entry.id!r} failed to load: {entry.error}")
            return entry
        assert entry.profile is not None
        entry.detector = self._spec(entry.profile)
        return entry

    def _spec(self, profile: CameraProfile) -> DetectorSpec:
        return detector_spec(profile, self.settings.model)

    def check_spec(self, spec: DetectorSpec) -> None:
        """Refuse an input size whose every frame would be over MOHE_MAX_WORK_MPX (and whose
        session alone would take gigabytes) before anything is loaded (`DetectorRefused`,
        422)."""
        size = spec.input_size
        if size is not None and size * size > self.settings.max_work_px:
            raise DetectorRefused(
                f"detector.input_size: {size} px is {size * size / 1e6:.1f} M detector input "
                f"pixels per frame, over the {self.settings.max_work_mpx:g} M of "
                f"MOHE_MAX_WORK_MPX: at most {math.isqrt(self.settings.max_work_px)} px"
            )

    def check_model_place(self, spec: DetectorSpec) -> None:
        """A model a client names (PUT) lies in a models folder: HOME/models or the folder
        holding MOHE_MODEL's model folder; nothing else on the disk is opened for a request."""
        if spec.model == self.settings.model:
            return
        roots = {self.settings.home / "models", self.settings.model.parent.parent}
        where = spec.model if spec.model.is_absolute() else Path.cwd() / spec.model
        resolved = Path(os.path.realpath(where))
        if not any(resolved.is_relative_to(os.path.realpath(r)) for r in roots):
            shown = " or ".join(sorted(str(r) for r in roots))
            raise DetectorRefused(
                f"detector.model: a profile's model is a name (such as 'centernet') or an "
                f".onnx file under {shown}; got {str(spec.model)[:200]!r}"
            )

    def reserve_session(self, spec: DetectorSpec, camera_id: str) -> None:
        """Check that ``camera_id`` may use ``spec`` (`check_model_place`, `check_spec`, and
        MOHE_MAX_SESSIONS counting the sessions the other cameras use) and load its session:
        what PUT does before it writes a profile. Raises DetectorRefused (422) or
        SessionLimit (409)."""
        self.check_model_place(spec)
        others = {e.detector for c, e in self.cameras.items()
                  if c != camera_id and e.detector is not None}
        self._reserve(spec, others)
        if spec not in self.detectors and not spec.model.is_file():
            raise DetectorRefused(f"detector.model: no model file at {str(spec.model)!r}")
        try:
            self._session(spec)
        except Exception as exc:
            raise DetectorRefused(f"detector.model: {_session_error(exc)}") from exc

    def _reserve(self, spec: DetectorSpec, in_use: set[DetectorSpec]) -> None:
        self.check_spec(spec)
        cap = self.settings.max_sessions
        if spec not in in_use and len(in_use) >= cap:
            raise SessionLimit(
                f"detector session limit reached: {len(in_use)} distinct (model, input size) "
                f"sessions are in use, MOHE_MAX_SESSIONS={cap}; use the model and input size "
                f"of another camera ({_describe_specs(in_use)}) or raise MOHE_MAX_SESSIONS"
            )

    def _session(self, spec: DetectorSpec) -> DetectorLike:
        """The cached session for ``spec``, loaded (once, under a lock) when missing."""
        detector = self.detectors.get(spec)
        if detector is not None:
            return detector
        with self._loading:
            detector = self.detectors.get(spec)
            if detector is None:
                from app import __version__

                self.check_spec(spec)
                detector = self.loader(spec, self.settings)
                self.detectors = {**self.detectors, spec: detector}
                self.metrics.model_info.labels(spec.model.stem).info(
                    {"name": spec.model.stem, "version": __version__}
                )
        return detector

    def free_sessions(self) -> list[DetectorSpec]:
        """Drop the detector sessions no registered camera uses (frames in flight keep
        theirs until they end); returns the specs freed."""
        with self._loading:
            used = {e.detector for e in self.cameras.values() if e.detector is not None}
            unused = [spec for spec in self.detectors if spec not in used]
            if unused:
                self.detectors = {s: d for s, d in self.detectors.items() if s in used}
        if unused:
            note_peak()  # the sessions' memory goes back to the OS at the next trim
            log.info("detector sessions freed: %s", _describe_specs(set(unused)))
        return unused

    def detector_for(self, entry: CameraEntry) -> DetectorLike:
        """The shared detector session serving this camera. A camera replaced or removed
        since (a frame that was already on its way) gets 503 rather than loading a session
        nobody would free; an ad-hoc profile's session is loaded on first use."""
        assert entry.detector is not None, f"camera {entry.id!r} has no profile"
        detector = self.detectors.get(entry.detector)
        if detector is not None:
            return detector
        if entry.registered and self.cameras.get(entry.id) is not entry:
            raise CameraUnavailable(f"camera {entry.id!r} was changed or removed meanwhile; "
                                    "send the frame again")
        return self._session(entry.detector)

    def model_names(self) -> list[str]:
        """The loaded models by file stem: the detector sessions, and the pose model once a
        people=keypoints request has loaded it."""
        names = {spec.model.stem for spec in self.detectors}
        if self._pose is not None:
            names.add(POSE_MODEL)
        return sorted(names)

    def pose(self) -> PoseEstimator:
        """The shared MoveNet session (loaded on first use, once whatever the threads)."""
        with self._pose_lock:
            if self._pose is None:
                from app.detection.pose import PoseEstimator

                self._pose = PoseEstimator.from_path(
                    pose_model_path(self.settings), intra_op_threads=self.settings.threads,
                    providers=self.settings.providers or None,
                )
            return self._pose

    def new_tracker(self, entry: CameraEntry) -> TrackerLike:
        """A fresh tracker for one stream of this camera."""
        assert entry.profile is not None
        return self.tracker_factory(entry.profile)

    def warm_up(self) -> None:
        """One frame per camera at its own frame size and input mode (the guided band is
        computed here, once per camera); then ready."""
        for entry in list(self.cameras.values()):
            if entry.profile is None:
                continue
            width, height = entry.profile.image_size
            blank = np.zeros((height, width, 3), np.uint8)
            detector = self.detector_for(entry)
            run_frame(blank, plan_image(blank, entry.profile, detector, EstimateOptions()),
                      detector)
        self.ready = True

    # -- frames ---------------------------------------------------------------------------

    def add_listener(self, listener: ResultListener) -> None:
        """Call ``listener(entry, measured)`` after every frame of a registered camera."""
        self._listeners.append(listener)

    def check(self, entry: CameraEntry, options: EstimateOptions | FrameOptions) -> FrameOptions:
        """The options settled for this camera (`frame_options`): refused (422) when the
        camera cannot serve them, before the body is read. Options already settled for the
        camera's current profile are returned as they are."""
        assert entry.profile is not None
        class_names = self.detector_for(entry).class_names
        if isinstance(options, FrameOptions):
            if options.serves(entry.profile, class_names):
                return options
            options = options.request
        settled = frame_options(entry.profile, options, class_names)
        if settled.people == "keypoints" and self._pose is None:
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
            return admit(header, settled, self.detector_for(entry), self.limits,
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
            return plan_frame(self.check(entry, options), self.detector_for(entry),
                              int(width), int(height))
        settled = self.check(entry, options)
        return self.admit(read_header(image), entry, settled,
                          reducible=not annotate and settled.people == "box")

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
        entry = self.resolve(camera)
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
        entry = self.resolve(camera)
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
        decoding and the detector's pre-processing on a worker thread, the session runs
        alone on the inference executor, post-processing, HE-Net and drawing on a worker
        thread again. Under load the executor so runs sessions back to back while other
        frames are prepared and finished. With people=keypoints, MoveNet follows in the
        same three hops (crops on a worker thread, its session runs on the inference
        executor, the people re-measured on a worker thread). Each hop runs to completion
        even when the caller is cancelled (a client gone), so the slot and the pixel budget
        are held as long as the frame's pixels exist. ``tiles`` draws the detector's
        high-resolution inputs when annotating. ``origin`` says who waits for the frame: a
        ``client`` (a request, a stream) is admitted before the ``source`` frames waiting
        (`FrameScheduler`). ``stream``: the name of the stream the frame belongs to, told
        to the listeners. ``plan``: the frame's plan when it was already admitted
        (`admit_frame`, for the same camera entry), not made again."""
        if plan is None or plan.profile is not entry.profile:
            plan = self.plan(data, entry, options, annotate=annotate)
        pixels = plan.width * plan.height
        if not isinstance(data, np.ndarray) and (pixels >= PEAK_FRAME_PX or len(data) >= 1 << 20):
            note_peak()  # trimmed (at the next tick) once this frame is freed
        stages = self._stages(data, entry, plan, tracker=tracker, annotate=annotate,
                              tiles=tiles, stream=stream)
        async with self.admission.slot(origin), self.pixels.hold(pixels), \
                self._admitted_frame():
            value: Any = None
            try:
                while True:
                    executor, hop = stages.send(value)
                    value = await run_to_completion(executor, hop)
            except StopIteration as done:
                measured: Measured = done.value
                return measured
            finally:
                stages.close()

    def _stages(
        self, image: bytes | npt.NDArray[np.uint8], entry: CameraEntry, plan: FramePlan, *,
        tracker: TrackerLike | None, annotate: bool, tiles: bool = False,
        stream: str | None = None,
    ) -> Generator[_Hop, Any, Measured]:
        """The one sequence of a planned frame's stages, as hops: each yields (executor,
        work) and is sent the work's result; None is a worker thread (`run_async`), the
        inference executor the session runs. `run` does every hop on the caller's thread."""
        detector = self.detector_for(entry)
        start = time.perf_counter()

        def prepare() -> FrameJob:
            bgr, decode_ms, reduced = self._decode(image, plan.reduce_to)
            return prepare_frame(bgr, plan, detector, decode_ms=decode_ms, reduced=reduced)

        def detected(outputs: InferenceOutputs) -> tuple[FrameResult, PoseJob | None]:
            result = finish_frame(job, detector, outputs)
            return result, self._pose_prepare(result) if plan.options.people == "keypoints" \
                else None

        job: FrameJob = yield None, prepare
        outputs = yield self.executor, functools.partial(self._infer, job, detector, entry)
        result, pose_job = yield None, functools.partial(detected, outputs)
        if pose_job is not None:
            # No people, no session run: the executor is not queued for nothing.
            keypoints, infer_ms = ((yield self.executor, functools.partial(
                self._pose_infer, pose_job, entry)) if pose_job.rows.size
                else (np.zeros((0, 17, 3)), 0.0))
            result = yield None, functools.partial(
                apply_keypoints, pose_job.result, plan.options, pose_job.rows, keypoints,
                pose_ms=pose_job.prepare_ms + infer_ms,
            )
        measured: Measured = yield None, functools.partial(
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

    @contextlib.asynccontextmanager
    async def _admitted_frame(self) -> AsyncIterator[None]:
        """Counts a frame from its admission to its answer (what ``_infer`` looks at)."""
        with self._lanes:
            self._admitted += 1
        try:
            yield
        finally:
            with self._lanes:
                self._admitted -= 1

    def _infer(self, job: FrameJob, detector: DetectorLike, entry: CameraEntry) -> InferenceOutputs:
        """`_run_session`, a failure counted in mohe_inference_failures_total."""
        try:
            return self._run_session(job, detector)
        except InferenceFailed:
            self.metrics.failures.labels(entry.id).inc()
            raise

    def _run_session(self, job: FrameJob, detector: DetectorLike) -> InferenceOutputs:
        """Stage 2 (the inference executor): the detector's session runs.

        A frame alone in the service runs on the session with every thread (the lowest
        latency). When other frames are admitted too, runs go on the detector's shared
        session (fewer threads each), side by side: more frames per second on the same
        cores. A shared run waits for a lone one to end instead of squeezing in beside it:
        three busy threads on two cores slow the lone run's every parallel step."""
        if not getattr(detector, "has_shared_session", False):
            self.metrics.session_runs.labels("alone").inc()
            return infer_frame(job, detector)
        with self._lanes:
            shared = self._admitted > 1 or self._shared_running > 0
            if shared:
                while self._alone_running:
                    self._lanes.wait()
                self._shared_running += 1
            else:
                self._alone_running = True
        self.metrics.session_runs.labels("shared" if shared else "alone").inc()
        try:
            return infer_frame(job, detector, shared=shared)
        finally:
            with self._lanes:
                if shared:
                    self._shared_running -= 1
                else:
                    self._alone_running = False
                self._lanes.notify_all()

    def _pose_prepare(self, result: FrameResult) -> PoseJob:
        """Pose stage 1 (a worker thread): the plausible people's boxes cut out for MoveNet."""
        start = time.perf_counter()
        rows = people_to_pose(result)
        pose = self.pose()
        assert result.image_bgr is not None, "the pipeline keeps the frame it decoded"
        crops = pose.crop(result.image_bgr, result.detections.xyxy[rows])
        return PoseJob(result, rows, crops, (time.perf_counter() - start) * 1000.0)

    def _pose_infer(self, job: PoseJob, entry: CameraEntry) -> tuple[F64, float]:
        """Pose stage 2 (the inference executor): MoveNet's session runs alone. Returns the
        keypoints (P, 17, 3) x px, y px, score and the time, ms."""
        start = time.perf_counter()
        try:
            keypoints = job.crops.to_frame(self.pose().infer(job.crops))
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
        if self.cameras.get(entry.id) is entry:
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

    def close(self) -> None:
        """Stop the inference executor (frames in flight are cancelled)."""
        self.executor.shutdown(wait=False, cancel_futures=True)

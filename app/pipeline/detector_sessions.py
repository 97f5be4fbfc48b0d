"""The detector sessions: one ONNX Runtime session per distinct (model, input size), and the
lanes their runs take.

* `DetectorSessions` caches the sessions the cameras share, loaded once under a lock, at
  most MOHE_MAX_SESSIONS of them; a model a client names must lie in a models folder and an
  input size must fit MOHE_MAX_WORK_MPX before anything is loaded; sessions no camera uses
  any more are freed. The pose session (people=keypoints, MoveNet) is loaded once on first
  use and shared too.
* `InferenceLanes` is where the sessions run: the inference executor
  (MOHE_INFERENCE_WORKERS threads), and the choice of session per run: a frame alone in the
  service runs on the session with every thread, frames admitted together run side by side
  on the detector's fewer-threads shared session (``shared_threads``).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import os
import threading
from collections.abc import AsyncIterator, Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

from app.camera.profile import CameraProfile
from app.core.config import Settings
from app.core.errors import MoheError
from app.core.memory import note_peak
from app.core.metrics import Metrics
from app.core.paths import POSE_MODEL, package_model_path, resolve_model
from app.pipeline.estimate import FrameJob, infer_frame
from app.pipeline.plan import DetectorLike
from app.pipeline.schedule import prestart

if TYPE_CHECKING:
    from app.detection.detector import InferenceOutputs
    from app.detection.pose import PoseEstimator

log = logging.getLogger("mohe")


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


def pose_model_path(settings: Settings) -> Path:
    """Where `mohe models fetch` puts the pose model people=keypoints runs, under
    MOHE_HOME (``HOME/models/NAME/NAME.onnx``)."""

    return package_model_path(POSE_MODEL, settings.home / "models")


class DetectorRefused(MoheError):
    """A profile's detector that may not or cannot be loaded (422); the detail names the
    field."""

    status = 422
    code = "invalid_profile"


class SessionLimit(MoheError):
    """One more distinct detector session would be over MOHE_MAX_SESSIONS (409)."""

    status = 409
    code = "session_limit"


def session_error(exc: Exception) -> str:
    """Why a camera's detector session is not there, in one line (at most 300 characters)."""
    text = exc.detail if isinstance(exc, MoheError) else f"{type(exc).__name__}: {exc}"
    text = " ".join(text.split())
    return text if len(text) <= 300 else text[:299] + "…"


def describe_specs(specs: set[DetectorSpec]) -> str:
    """The sessions as ``model@input size``, sorted, comma-separated."""
    return ", ".join(sorted(f"{s.model.stem}@{s.input_size or 'default'}" for s in specs))


class DetectorSessions:
    """The detector sessions by spec, shared by every camera that uses one, and the pose
    session. ``loader`` builds a detector per spec (tests pass stand-ins).

    ``detectors`` is replaced, never changed in place: readers on other threads see the
    cache before or after a load or a free, never half-way."""

    def __init__(self, settings: Settings, loader: DetectorLoader, metrics: Metrics) -> None:
        self.settings = settings
        self.loader = loader
        self.metrics = metrics
        self.detectors: dict[DetectorSpec, DetectorLike] = {}
        #: Held while a detector session loads or the cache changes.
        self._loading = threading.Lock()
        self._pose: PoseEstimator | None = None
        self._pose_lock = threading.Lock()
        #: The thread every session is loaded on, started here at the service's priority:
        #: ONNX Runtime's threads inherit the priority of the thread that loads their
        #: session, and a load asked for from a lower-priority thread (a pulled source's
        #: frame, a large frame's) must not leave a session running below the others.
        self._loader_thread = prestart(
            ThreadPoolExecutor(max_workers=1, thread_name_prefix="mohe-load"), 1)

    def spec(self, profile: CameraProfile) -> DetectorSpec:
        """The session ``profile`` uses (`detector_spec` with MOHE_MODEL as the default)."""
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

    def check_cap(self, spec: DetectorSpec, in_use: set[DetectorSpec]) -> None:
        """Refuse ``spec`` when it is new beside the sessions ``in_use`` and those are
        MOHE_MAX_SESSIONS already (`SessionLimit`, 409), or its input size is too large."""
        self.check_spec(spec)
        cap = self.settings.max_sessions
        if spec not in in_use and len(in_use) >= cap:
            raise SessionLimit(
                f"detector session limit reached: {len(in_use)} distinct (model, input size) "
                f"sessions are in use, MOHE_MAX_SESSIONS={cap}; use the model and input size "
                f"of another camera ({describe_specs(in_use)}) or raise MOHE_MAX_SESSIONS"
            )

    def get(self, spec: DetectorSpec) -> DetectorLike | None:
        """The loaded session for ``spec``, None when it is not loaded."""
        return self.detectors.get(spec)

    def session(self, spec: DetectorSpec) -> DetectorLike:
        """The cached session for ``spec``, loaded (once, under a lock) when missing; another
        input size of a model already loaded reuses its ONNX Runtime sessions
        (`sibling`)."""
        detector = self.detectors.get(spec)
        if detector is not None:
            return detector
        with self._loading:
            detector = self.detectors.get(spec)
            if detector is None:
                from app import __version__

                self.check_spec(spec)
                detector = self.sibling(spec) or self._loader_thread.submit(
                    self.loader, spec, self.settings).result()
                self.detectors = {**self.detectors, spec: detector}
                self.metrics.model_info.labels(spec.model.stem).info(
                    {"name": spec.model.stem, "version": __version__}
                )
        return detector

    def sibling(self, spec: DetectorSpec) -> DetectorLike | None:
        """``spec``'s detector made from a loaded one of the same model file, when the
        model takes any input size (`Detector.resized`: the same sessions, no load); None
        when there is none to make it from (the loader then loads it). Only for an input
        size given: the model's default size is the loader's to work out."""
        if spec.input_size is None:
            return None
        for loaded_spec, loaded in self.detectors.items():
            resized = getattr(loaded, "resized", None)
            if loaded_spec.model == spec.model and resized is not None \
                    and getattr(loaded.info, "dynamic_hw", False):
                made: DetectorLike = resized(spec.input_size)
                return made
        return None

    def keep_only(self, used: set[DetectorSpec]) -> list[DetectorSpec]:
        """Drop the sessions not in ``used`` (frames in flight keep theirs until they end);
        returns the specs freed."""
        with self._loading:
            unused = [spec for spec in self.detectors if spec not in used]
            if unused:
                self.detectors = {s: d for s, d in self.detectors.items() if s in used}
        if unused:
            note_peak()  # the sessions' memory goes back to the OS at the next trim
            log.info("detector sessions freed: %s", describe_specs(set(unused)))
        return unused

    @property
    def pose_loaded(self) -> bool:
        """Whether the pose session is loaded (a people=keypoints frame has run)."""
        return self._pose is not None

    def pose(self) -> PoseEstimator:
        """The shared MoveNet session (loaded on first use, once whatever the threads)."""
        with self._pose_lock:
            if self._pose is None:
                from app.detection.pose import PoseEstimator

                self._pose = self._loader_thread.submit(functools.partial(
                    PoseEstimator.from_path, pose_model_path(self.settings),
                    intra_op_threads=self.settings.threads,
                    providers=self.settings.providers or None,
                )).result()
            return self._pose

    def close(self) -> None:
        """Stop the loading thread."""
        self._loader_thread.shutdown(wait=False)

    def model_names(self) -> list[str]:
        """The loaded models by file stem: the detector sessions, and the pose model once a
        people=keypoints request has loaded it."""
        names = {spec.model.stem for spec in self.detectors}
        if self._pose is not None:
            names.add(POSE_MODEL)
        return sorted(names)


class InferenceLanes:
    """The inference executor and which detector session each run takes (`run`).

    Counts the frames admitted now (from admission to answer, `admitted`) and the runs going
    on on the lone-frame session (every thread) and on the shared one."""

    def __init__(self, workers: int, metrics: Metrics) -> None:
        self.metrics = metrics
        self.executor = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="mohe-infer")
        self._lanes = threading.Condition()
        self._admitted = 0
        self._alone_running = False
        self._shared_running = 0

    @contextlib.asynccontextmanager
    async def admitted(self) -> AsyncIterator[None]:
        """Counts a frame from its admission to its answer (what `run` looks at)."""
        with self._lanes:
            self._admitted += 1
        try:
            yield
        finally:
            with self._lanes:
                self._admitted -= 1

    def run(self, job: FrameJob, detector: DetectorLike, *,
            background: bool = False) -> InferenceOutputs:
        """A frame's detector session run (on the inference executor).

        A frame alone in the service runs on the session with every thread (the lowest
        latency). When other frames are admitted too, runs go on the detector's shared
        session (fewer threads each), side by side: more frames per second on the same
        cores. A shared run waits for a lone one to end instead of squeezing in beside it:
        three busy threads on two cores slow the lone run's every parallel step.
        ``background`` (a pulled source's frame, on a lower-priority thread) always takes
        the shared session: a client's frame arriving during its run never waits for it,
        and its work stays on its own lower-priority thread."""
        if not getattr(detector, "has_shared_session", False):
            self.metrics.session_runs.labels("alone").inc()
            return infer_frame(job, detector)
        with self._lanes:
            shared = background or self._admitted > 1 or self._shared_running > 0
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

    def close(self) -> None:
        """Stop the inference executor (frames in flight are cancelled)."""
        self.executor.shutdown(wait=False, cancel_futures=True)

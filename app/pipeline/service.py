"""The measuring service: the one object that serves cameras, detector sessions and frames.

Everything that measures goes through `MeasureService`: the HTTP routes, ``/stream``,
``mohe estimate``, ``mohe eval`` and the benchmarks. It composes three parts, each in its
own module:

* the cameras (`app.pipeline.camera_registry`): profiles loaded (and reloaded) from the
  calibrations folder, each with its counters and latest result; a profile file or object
  can also be measured ad hoc;
* the detector sessions and their lanes (`app.pipeline.detector_sessions`): one session per
  distinct (model, input size), shared by the cameras, at most MOHE_MAX_SESSIONS, freed
  when no camera uses them; the inference executor, with a second, fewer-threads session of
  the same model for runs while other frames are admitted; the pose session;
* the frame path (`app.pipeline.frame_service`): bytes or a BGR array → plan → decode →
  detect → measure → FrameResult, synchronously (`run`) or admitted and staged over worker
  threads and the inference executor (`run_async`), and the listeners told of every frame.

The operations are the parts' own (``service.lookup`` is the registry's ``lookup``); the
service adds readiness and the per-stream trackers.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

from app.camera.profile import CameraProfile
from app.core.config import Settings
from app.core.errors import NotReady
from app.core.metrics import Metrics
from app.pipeline.camera_registry import CameraEntry, CameraRegistry
from app.pipeline.detector_sessions import (
    DetectorLoader,
    DetectorSessions,
    DetectorSpec,
    InferenceLanes,
    load_detector,
)
from app.pipeline.frame_service import FrameService, TrackerLike, default_tracker
from app.pipeline.plan import DetectorLike
from app.pipeline.schedule import FrameScheduler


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
        self.tracker_factory = tracker_factory
        self.metrics = metrics or Metrics()
        #: Profiles loaded, detector sessions loaded and warmed up: frames are served.
        self.ready = False
        self.sessions = DetectorSessions(settings, loader, self.metrics)
        self.lanes = InferenceLanes(settings.inference_workers, self.metrics)
        self.registry = CameraRegistry(settings, self.sessions, self.metrics)
        self.frames = FrameService(settings, self.registry, self.sessions, self.lanes,
                                   self.metrics)
        # The cameras (`CameraRegistry`).
        self.load = self.registry.load
        self.reload = self.registry.reload
        self.lookup = self.registry.lookup
        self.resolve = self.registry.resolve
        self.reserve_session = self.registry.reserve_session
        self.detector_for = self.registry.detector_for
        # The sessions (`DetectorSessions`).
        self.model_names = self.sessions.model_names
        # The frames (`FrameService`).
        self.add_listener = self.frames.add_listener
        self.check = self.frames.check
        self.admit = self.frames.admit
        self.admit_frame = self.frames.admit_frame
        self.run = self.frames.run
        self.run_async = self.frames.run_async
        self.measure_boxes = self.frames.measure_boxes

    @property
    def cameras(self) -> dict[str, CameraEntry]:
        """The registered cameras by id (replaced, never changed in place, by a reload)."""
        return self.registry.cameras

    @property
    def default_camera(self) -> str | None:
        return self.registry.default_camera

    @property
    def detectors(self) -> dict[DetectorSpec, DetectorLike]:
        """The loaded detector sessions by spec."""
        return self.sessions.detectors

    @property
    def executor(self) -> ThreadPoolExecutor:
        """The inference executor (MOHE_INFERENCE_WORKERS threads)."""
        return self.lanes.executor

    @property
    def admission(self) -> FrameScheduler:
        """The frames admitted at once, clients before pulled sources."""
        return self.frames.admission

    def camera(self, camera_id: str | None) -> CameraEntry:
        """The entry that serves ``camera_id``: 503 not ready or in error, 404 unknown."""
        if not self.ready:
            raise NotReady("the service is still loading profiles and detector sessions")
        return self.registry.serving(camera_id)

    def warm_up(self) -> None:
        """One frame per camera at its own frame size and input mode (the guided band is
        computed here, once per camera); then ready."""
        self.frames.warm_up()
        self.ready = True

    def new_tracker(self, entry: CameraEntry) -> TrackerLike:
        """A fresh tracker for one stream of this camera."""
        assert entry.profile is not None
        return self.tracker_factory(entry.profile)

    def close(self) -> None:
        """Stop the inference executor and the frame threads (frames in flight are
        cancelled)."""
        self.lanes.close()
        self.frames.close()
        self.sessions.close()

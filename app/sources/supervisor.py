"""Pulled sources start and stop with their cameras, and measure through the service.

`SourceSupervisor.sync` compares the service's cameras with the sources running: a camera
whose profile names a ``source`` gets one (restarted when the source changes), a camera
removed or without a source has its source stopped. Each source frame goes through
`MeasureService.run_async` with the camera's current entry (so a reloaded profile applies
at the next frame) and one tracker per source, exactly as a ``/stream`` frame does, except
that a client's frame is admitted first (``origin="source"``). A source frame is admitted
as an upload of its size would be (MOHE_MAX_PIXELS, MOHE_MAX_WORK_MPX, the camera's aspect
ratio): a refused one stops its source in ``error`` with the reason, before any detector
work. At most MOHE_MAX_SOURCES sources run; the cameras beyond wait in ``error``.

In a fleet, ``may_pull`` says which cameras this replica holds: only those sources run, and
each frame is measured only while it still holds the camera, so a replica whose hold has
lapsed (a pause, a lost lease) never measures one more frame.
"""

from __future__ import annotations

import asyncio
import functools
import logging
from collections.abc import Callable
from typing import Protocol

from app.camera.profile import CameraProfile
from app.core.errors import MoheError
from app.core.urls import mask_url
from app.pipeline.decode import ImageHeader
from app.pipeline.frame_service import TrackerLike
from app.pipeline.options import EstimateOptions
from app.pipeline.service import MeasureService
from app.sources.manager import FrameRefused, Measure, SourceConfig, SourceManager
from app.sources.worker import SourceFrame

log = logging.getLogger("mohe.sources")


class StreamRecorder(Protocol):
    """What the supervisor tells of each source's stream (`app.events.recorder` does it)."""

    def wrap(self, tracker: TrackerLike, camera: str, stream: str) -> TrackerLike:
        """``tracker`` reporting its tracks as ``stream`` of ``camera``."""
        ...

    def end_stream(self, camera: str, stream: str) -> None:
        """``stream`` of ``camera`` ended: its open tracks end."""
        ...

    def forget(self, camera: str) -> None:
        """The camera was removed: its streams end and its history goes."""
        ...

#: The stream name of a camera's pulled source in events and track history.
SOURCE_STREAM = "source"


class SourceSupervisor:
    """The sources of ``service``'s cameras, run by ``manager``, reporting to ``recorder``."""

    def __init__(
        self, service: MeasureService, manager: SourceManager, recorder: StreamRecorder,
        tracker_factory: Callable[[CameraProfile], TrackerLike],
    ) -> None:
        self.service = service
        self.manager = manager
        self.recorder = recorder
        #: Plain trackers: the recorder wraps each as the camera's ``source`` stream.
        self.tracker_factory = tracker_factory
        #: Whether this process may pull (and measure) a camera now; None: every camera.
        self.may_pull: Callable[[str], bool] | None = None
        self._syncing = asyncio.Lock()

    def pulls(self, camera_id: str) -> bool:
        """Whether this process may pull ``camera_id`` now."""
        return self.may_pull is None or self.may_pull(camera_id)

    def wanted(self) -> dict[str, SourceConfig]:
        """The source each loaded camera's profile names, as it names it: the manager's
        `SourcePolicy` takes a relative file path from MOHE_HOME (the checkout by default),
        as the calibrations and models are, and shows it relative."""
        out = {}
        for camera_id, entry in self.service.cameras.items():
            source = entry.profile.source if entry.profile is not None else None
            if source is not None:
                out[camera_id] = SourceConfig(source.url, source.fps, source.loop)
        return out

    def check(self, profile: CameraProfile) -> None:
        """Refuse a profile whose source the policy never opens (SourceRefused: 422 naming
        ``source.url``), before it is written."""
        if profile.source is not None:
            self.manager.policy.check(profile.source.url)

    async def sync(self) -> None:
        """Start, restart and stop sources to match the cameras (on the event loop), one
        sync at a time."""
        async with self._syncing:
            await self._sync()

    async def _sync(self) -> None:
        wanted = {c: config for c, config in self.wanted().items() if self.pulls(c)}
        for camera_id in [c for c in list(self.service.cameras) if c not in wanted]:
            if camera_id in self.manager:
                await self.manager.stop(camera_id)
        for camera_id in self.running() + self.manager.waiting():
            if camera_id not in self.service.cameras:
                await self.manager.stop(camera_id)
                self.recorder.forget(camera_id)
        for camera_id, config in wanted.items():
            current = self.manager.config(camera_id)
            if current == config:
                continue
            if current is not None:
                await self.manager.stop(camera_id)
            if not self.manager.has_room():
                self.manager.refuse(camera_id, config)
                continue
            log.info("camera %s: pulling %s%s", camera_id, mask_url(config.url),
                     f" at up to {config.fps:g} fps" if config.fps else "")
            on_stop = functools.partial(self.recorder.end_stream, camera_id, SOURCE_STREAM)
            self.manager.start(camera_id, config, self._measure(camera_id), on_stop=on_stop,
                               admit_size=functools.partial(self._admit_size, camera_id))

    def running(self) -> list[str]:
        return [w.camera_id for w in self.manager.workers()]

    def _admit_size(self, camera_id: str, width: int, height: int) -> str | None:
        """Why frames of ``width`` x ``height`` would be refused (None: admitted), checked
        on the reader thread when the source opens, before any frame is converted."""
        entry = self.service.cameras.get(camera_id)
        if entry is None or entry.profile is None:
            return None
        try:
            self.service.admit(ImageHeader("frame", width, height), entry, EstimateOptions())
        except MoheError as exc:
            return f"frame {width}x{height} refused: {exc.detail}"
        return None

    def _measure(self, camera_id: str) -> Measure:
        service = self.service
        entry = service.cameras[camera_id]
        assert entry.profile is not None
        tracker = self.recorder.wrap(self.tracker_factory(entry.profile), camera_id,
                                     SOURCE_STREAM)
        options = EstimateOptions()

        async def measure(frame: SourceFrame) -> None:
            current = service.cameras.get(camera_id)
            if current is None or current.profile is None or not self.pulls(camera_id):
                return
            try:
                plan = service.admit_frame(frame.bgr, current, options)
            except MoheError as exc:
                height, width = frame.bgr.shape[:2]
                raise FrameRefused(f"frame {width}x{height} refused: {exc.detail}") from None
            await service.run_async(frame.bgr, current, options, tracker=tracker,
                                    origin="source", stream=SOURCE_STREAM, plan=plan)

        return measure

    def status(self, camera_id: str) -> dict[str, object] | None:
        """The camera's source status (URL masked), None when it has no source."""
        return self.manager.status(camera_id)

    async def stop_all(self) -> None:
        await self.manager.stop_all()

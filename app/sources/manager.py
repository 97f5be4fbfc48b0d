"""Every pulled source of the service: one reader thread and one measuring task per camera.

The reader (`SourceWorker`) decodes; the measuring task asks it for the newest frame at most
``fps`` times a second and runs it through the service's pipeline (the ``measure``
callback, the same one /stream uses), so a source costs the detector no more than its
``fps`` and never queues frames. A source whose frames take longer to measure than its
``fps`` allows shows as ``behind`` with the frames per second it gets (``fps_achieved``).

At most ``max_sources`` (MOHE_MAX_SOURCES) run at once: a camera's source beyond them is
not started and shows state ``error`` with the reason, until another source stops.
A frame `measure` refuses (`FrameRefused`) stops its source in ``error``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

from app.core.memory import note_peak
from app.core.urls import mask_url
from app.sources.capture import Backend
from app.sources.policy import UNRESTRICTED, SourcePolicy
from app.sources.worker import AdmitSize, Backoff, SourceFrame, SourceStatus, SourceWorker

log = logging.getLogger("mohe.sources")

#: Measures one frame of a camera; raising is logged and the source goes on.
Measure = Callable[[SourceFrame], Awaitable[None]]
#: Called once the measuring task of a camera's source has ended (its streams end).
OnStop = Callable[[], None]

#: Frames in a row measured past (or within) their due time that make a source behind
#: (or on time again).
BEHIND_AFTER = 3
#: The window ``fps_achieved`` is measured over, seconds.
FPS_WINDOW_S = 10.0


class FrameRefused(Exception):
    """`measure` refused a source's frame (its size, its cost): ``str`` says why."""


@dataclass(frozen=True)
class SourceConfig:
    """What a profile's ``source`` says: the URL, the most frames per second to measure
    (None: as fast as the pipeline measures), and whether a file plays in a loop."""

    url: str
    fps: float | None = None
    loop: bool = False


@dataclass
class _Running:
    config: SourceConfig
    worker: SourceWorker
    task: asyncio.Task[None]


class Pace:
    """Whether a source keeps its ``fps``: a frame measured after the next one was due is
    late; `BEHIND_AFTER` late frames in a row make the source behind, as many on time make
    it live again. Without ``fps`` (as fast as it measures) a source is never behind."""

    def __init__(self, fps: float | None) -> None:
        self.interval = 1.0 / fps if fps else 0.0
        self.behind = False
        self._streak = 0
        self._stamps: deque[float] = deque()

    def measured(self, late: bool, now: float) -> None:
        """Note a frame measured at ``now`` (monotonic s), ``late`` or on time."""
        self._stamps.append(now)
        while self._stamps and now - self._stamps[0] > FPS_WINDOW_S:
            self._stamps.popleft()
        if not self.interval:
            return
        if late != self.behind:
            self._streak += 1
            if self._streak >= BEHIND_AFTER:
                self.behind, self._streak = late, 0
        else:
            self._streak = 0

    def fps(self, now: float) -> float | None:
        """Frames measured per second over the last `FPS_WINDOW_S` (None before two)."""
        if len(self._stamps) < 2:
            return None
        span = max(now - self._stamps[0], self._stamps[-1] - self._stamps[0], 1e-6)
        return round((len(self._stamps) - 1) / span, 2)


async def pull(worker: SourceWorker, measure: Measure, fps: float | None) -> None:
    """Measure the newest frame of ``worker`` at most ``fps`` times a second until it stops
    (or its frames are refused)."""
    pace = Pace(fps)
    next_due = time.monotonic()
    failures = 0
    while True:
        wait = next_due - time.monotonic()
        if wait > 0:
            await asyncio.sleep(wait)
        frame = await worker.slot.next()
        if frame is None:
            return
        next_due = time.monotonic() + pace.interval
        try:
            await measure(frame)
        except asyncio.CancelledError:
            raise
        except FrameRefused as exc:
            log.warning("camera %s: source frames refused, source stopped: %s",
                        worker.camera_id, exc)
            del frame
            worker.refuse(str(exc))
            note_peak()  # the refused frame and the decoder's buffers go back to the OS
            return
        except Exception as exc:
            failures += 1
            # One line per failure streak start, not one per frame.
            if failures == 1:
                log.warning("camera %s: a source frame failed: %s", worker.camera_id,
                            getattr(exc, "detail", None) or repr(exc))
            continue
        failures = 0
        worker.count_measured()
        now = time.monotonic()
        pace.measured(now > next_due, now)
        worker.status.fps_achieved = pace.fps(now)
        worker.status.behind = pace.behind


class SourceManager:
    """Starts, stops and reports the sources of the service's cameras.

    backend: the decoder (``opencv`` or ``pyav``); timeout_s: open and read timeout;
    backoff: reconnect delays; policy: which sources may be opened; nice: nice steps
    below the service of each source's reader thread (MOHE_BACKGROUND_NICE).
    """

    def __init__(
        self, *, backend: Backend = "opencv", timeout_s: float = 5.0,
        backoff: Backoff | None = None, max_sources: int | None = None,
        policy: SourcePolicy = UNRESTRICTED, nice: int = 0,
    ) -> None:
        self.policy = policy
        self.nice = nice
        self.backend = backend
        self.timeout_s = timeout_s
        self.backoff = backoff or Backoff()
        self.max_sources = max_sources
        self._running: dict[str, _Running] = {}
        #: Sources not started for want of room (MOHE_MAX_SOURCES): config and status.
        self._waiting: dict[str, tuple[SourceConfig, SourceStatus]] = {}

    def __contains__(self, camera_id: str) -> bool:
        return camera_id in self._running or camera_id in self._waiting

    def has_room(self) -> bool:
        """Can one more source start (MOHE_MAX_SOURCES)?"""
        return self.max_sources is None or len(self._running) < self.max_sources

    def refuse(self, camera_id: str, config: SourceConfig) -> None:
        """Record ``camera_id``'s source as not started: no room (state ``error``)."""
        reason = (f"not started: {self.max_sources} pulled sources are running, the most "
                  "MOHE_MAX_SOURCES allows; it starts when another camera's source stops")
        if camera_id not in self._waiting:
            log.warning("camera %s: source %s %s", camera_id, mask_url(config.url), reason)
        status = SourceStatus(url=mask_url(config.url), state="error", reason=reason,
                              fps_target=config.fps)
        self._waiting[camera_id] = (config, status)

    def waiting(self) -> list[str]:
        """Cameras whose source waits for room, in the order they asked."""
        return list(self._waiting)

    def start(
        self, camera_id: str, config: SourceConfig, measure: Measure,
        on_stop: OnStop | None = None, admit_size: AdmitSize | None = None,
    ) -> None:
        """Start pulling ``config`` for ``camera_id`` (on the event loop); one per camera.
        ``admit_size`` refuses a source by the frame size it declares on open."""
        if camera_id in self._running:
            raise RuntimeError(f"camera {camera_id!r} already has a source running")
        if not self.has_room():
            raise RuntimeError(f"MOHE_MAX_SOURCES={self.max_sources} sources are running")
        self._waiting.pop(camera_id, None)
        worker = SourceWorker(
            camera_id, config.url, loop=config.loop, fps=config.fps, backend=self.backend,
            timeout_s=self.timeout_s, backoff=self.backoff, admit_size=admit_size,
            policy=self.policy, nice=self.nice,
        ).start()

        async def run() -> None:
            try:
                await pull(worker, measure, config.fps)
            finally:
                if on_stop is not None:
                    on_stop()

        task = asyncio.create_task(run(), name=f"mohe-source-{camera_id}")
        self._running[camera_id] = _Running(config, worker, task)

    async def stop(self, camera_id: str) -> None:
        """Stop a camera's source: its reader thread ends and its task is awaited."""
        self._waiting.pop(camera_id, None)
        running = self._running.pop(camera_id, None)
        if running is None:
            return
        stopped = await asyncio.to_thread(running.worker.stop, self.timeout_s + 5.0)
        if not stopped:
            log.warning("camera %s: source reader did not stop within %.0f s", camera_id,
                        self.timeout_s + 5.0)
        running.task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await running.task
        del running
        note_peak()  # its frames and decoder buffers go back to the OS at the next tick

    async def stop_all(self) -> None:
        """Stop every source (at shutdown); readers stop in parallel."""
        self._waiting.clear()
        await asyncio.gather(*(self.stop(c) for c in list(self._running)))

    def config(self, camera_id: str) -> SourceConfig | None:
        """The config of the camera's running source (None when none runs)."""
        running = self._running.get(camera_id)
        return running.config if running is not None else None

    def status(self, camera_id: str) -> dict[str, object] | None:
        """The `SourceStatus` of a camera's source as JSON, None when it has none."""
        running = self._running.get(camera_id)
        if running is not None:
            return running.worker.status.as_dict()
        waiting = self._waiting.get(camera_id)
        return waiting[1].as_dict() if waiting is not None else None

    def workers(self) -> list[SourceWorker]:
        return [r.worker for r in self._running.values()]

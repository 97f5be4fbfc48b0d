"""Every pulled source of the service: one reader thread and one measuring task per camera.

The reader (`SourceWorker`) decodes; the measuring task asks it for the newest frame at most
``fps`` times a second and runs it through the service's pipeline (the ``measure``
callback, the same one /stream uses), so a source costs the detector no more than its
``fps`` and never queues frames.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

from app.sources.capture import Backend
from app.sources.policy import UNRESTRICTED, SourcePolicy
from app.sources.worker import Backoff, SourceFrame, SourceWorker

log = logging.getLogger("mohe.sources")

#: Measures one frame of a camera; raising is logged and the source goes on.
Measure = Callable[[SourceFrame], Awaitable[None]]
#: Called once the measuring task of a camera's source has ended (its streams end).
OnStop = Callable[[], None]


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


async def pull(worker: SourceWorker, measure: Measure, fps: float | None) -> None:
    """Measure the newest frame of ``worker`` at most ``fps`` times a second until it stops."""
    interval = 1.0 / fps if fps else 0.0
    next_due = time.monotonic()
    failures = 0
    while True:
        wait = next_due - time.monotonic()
        if wait > 0:
            await asyncio.sleep(wait)
        frame = await worker.slot.next()
        if frame is None:
            return
        next_due = time.monotonic() + interval
        try:
            await measure(frame)
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            failures += 1
            # One line per failure streak start, not one per frame.
            if failures == 1:
                log.warning("camera %s: a source frame failed: %s", worker.camera_id,
                            getattr(exc, "detail", None) or repr(exc))
            continue
        failures = 0
        worker.count_measured()


class SourceManager:
    """Starts, stops and reports the sources of the service's cameras.

    backend: the decoder (``opencv`` or ``pyav``); timeout_s: open and read timeout;
    backoff: reconnect delays; policy: which sources may be opened.
    """

    def __init__(
        self, *, backend: Backend = "opencv", timeout_s: float = 5.0,
        backoff: Backoff | None = None, policy: SourcePolicy = UNRESTRICTED,
    ) -> None:
        self.policy = policy
        self.backend = backend
        self.timeout_s = timeout_s
        self.backoff = backoff or Backoff()
        self._running: dict[str, _Running] = {}

    def __contains__(self, camera_id: str) -> bool:
        return camera_id in self._running

    def start(
        self, camera_id: str, config: SourceConfig, measure: Measure,
        on_stop: OnStop | None = None,
    ) -> None:
        """Start pulling ``config`` for ``camera_id`` (on the event loop); one per camera."""
        if camera_id in self._running:
            raise RuntimeError(f"camera {camera_id!r} already has a source running")
        worker = SourceWorker(
            camera_id, config.url, loop=config.loop, fps=config.fps, backend=self.backend,
            timeout_s=self.timeout_s, backoff=self.backoff, policy=self.policy,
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

    async def stop_all(self) -> None:
        """Stop every source (at shutdown); readers stop in parallel."""
        await asyncio.gather(*(self.stop(c) for c in list(self._running)))

    def config(self, camera_id: str) -> SourceConfig | None:
        running = self._running.get(camera_id)
        return running.config if running is not None else None

    def status(self, camera_id: str) -> dict[str, object] | None:
        """The `SourceStatus` of a camera's source as JSON, None when it has none."""
        running = self._running.get(camera_id)
        return running.worker.status.as_dict() if running is not None else None

    def workers(self) -> list[SourceWorker]:
        return [r.worker for r in self._running.values()]

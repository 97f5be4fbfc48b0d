"""The one way cameras change at run time.

Every write to the calibrations folder (``PUT``, ``DELETE``, an ROI, markers or a calibration
saved) and every reload (``POST /cameras/reload``, SIGHUP) runs through `change`, one at a
time: the write, the reload, then the sources started or stopped to match.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from app.api.runtime import Runtime
from app.pipeline.camera_registry import CameraEntry, LoadReport
from app.pipeline.service import MeasureService

log = logging.getLogger("mohe")

T = TypeVar("T")


@dataclass(frozen=True)
class Changed(Generic[T]):
    """What a change gave: ``write``'s result, the reload's report, and the cameras as the
    reload left them (before any later change)."""

    result: T
    report: LoadReport
    cameras: Mapping[str, CameraEntry]


async def change(runtime: Runtime, service: MeasureService, write: Callable[[], T]) -> Changed[T]:
    """Run ``write`` (a change to the calibrations folder, on a worker thread), then read the
    folder again (on a worker thread too: sessions load off the event loop) and start or
    stop sources to match: one change at a time, whoever asks. A ``write`` that raises
    changes nothing and reloads nothing. A caller that goes away (a client disconnecting)
    does not stop a change half-way."""
    task = asyncio.ensure_future(_change(runtime, service, write))
    task.add_done_callback(_retrieve)
    return await asyncio.shield(task)


async def reload(runtime: Runtime, service: MeasureService) -> LoadReport:
    """Read the calibrations folder again and start/stop sources to match (one at a time)."""
    return (await change(runtime, service, _nothing)).report


def _nothing() -> None:
    return None


def _retrieve(task: asyncio.Future[Any]) -> None:
    if not task.cancelled():
        task.exception()  # looked at: a change whose caller left still logs nothing twice


async def _change(runtime: Runtime, service: MeasureService, write: Callable[[], T]) -> Changed[T]:
    async with runtime.reloading:
        shared = runtime.shared
        snapshot = await shared.begin() if shared is not None else None
        result = await asyncio.to_thread(write)
        if shared is not None:
            await shared.commit(snapshot)
        report = await asyncio.to_thread(service.reload)
        cameras = service.cameras  # replaced, never changed in place, by a reload
        await runtime.supervisor.sync()
    for camera_id in report.removed:
        runtime.recorder.forget(camera_id)
        for forget in runtime.forgetters:
            forget(camera_id)
        for callback in list(runtime.watchers.get(camera_id, ())):
            try:
                callback()
            except Exception:
                log.exception("a watcher of camera %s failed", camera_id)
    if report.added or report.changed or report.removed or report.errors:
        log.info("cameras reloaded: %s (added %s, changed %s, removed %s)", report.summary(),
                 list(report.added), list(report.changed), list(report.removed))
    else:
        log.info("cameras reloaded: %s, none changed", report.summary())
    return Changed(result, report, cameras)


def watch_sighup(runtime: Runtime, service: MeasureService) -> bool:
    """Reload on SIGHUP; False where signals cannot be handled (not the main thread)."""
    loop = asyncio.get_running_loop()

    def on_hup() -> None:
        task = loop.create_task(reload(runtime, service))
        task.add_done_callback(_log_reload_failure)

    try:
        loop.add_signal_handler(signal.SIGHUP, on_hup)
    except (NotImplementedError, RuntimeError, ValueError):
        return False
    return True


def _log_reload_failure(task: asyncio.Task[LoadReport]) -> None:
    if not task.cancelled() and task.exception() is not None:
        log.error("reload on SIGHUP failed: %s", task.exception())


def unwatch_sighup() -> None:
    """Stop reloading on SIGHUP (at shutdown)."""
    with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
        asyncio.get_running_loop().remove_signal_handler(signal.SIGHUP)

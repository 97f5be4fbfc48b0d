"""What runs beside the request path: events, history, pulled sources and MQTT.

`build_live` joins them to a `MeasureService`: the recorder listens to every measured frame
and wraps every stream's tracker; the supervisor starts each camera's source; the MQTT
bridge, when ``MOHE_MQTT_URL`` is set, is one more consumer of the events. `change` is the
one way cameras change at run time: every write to the calibrations folder (``PUT``,
``DELETE``, an ROI, markers or a calibration saved) and every reload (``POST
/cameras/reload``, SIGHUP) runs through it, one at a time.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, Generic, Protocol, TypeVar

from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from starlette.requests import HTTPConnection

from app.core.config import Settings
from app.events.hub import EventHub
from app.events.mqtt import MqttBridge
from app.events.recorder import EventRecorder
from app.pipeline.service import CameraEntry, LoadReport, MeasureService
from app.sources.manager import SourceManager
from app.sources.policy import SourcePolicy
from app.sources.supervisor import SourceSupervisor
from app.sources.worker import Backoff

log = logging.getLogger("mohe")

T = TypeVar("T")


class SharedProfiles(Protocol):
    """A store the calibrations folder mirrors (the fleet's Redis): every change checks it
    can reach it first, and publishes what the change wrote to the folder after."""

    async def begin(self) -> object:
        """Before a change: raise (503) when the store cannot be written; a snapshot."""
        ...

    async def commit(self, snapshot: object) -> None:
        """After the change wrote the folder: publish it; on failure restore the folder to
        ``snapshot`` and raise (503)."""
        ...


@dataclass
class Live:
    """The service's event hub, history recorder, source supervisor and MQTT bridge."""

    hub: EventHub
    recorder: EventRecorder
    supervisor: SourceSupervisor
    mqtt: MqttBridge | None = None
    reloading: asyncio.Lock = field(default_factory=asyncio.Lock)
    #: Told when their camera is removed (open /stream connections), by camera id.
    watchers: dict[str, set[Callable[[], None]]] = field(default_factory=dict)
    #: The store the folder mirrors in a fleet (None: the folder is the store).
    shared: SharedProfiles | None = None

    def on_removed(self, camera_id: str, callback: Callable[[], None]) -> Callable[[], None]:
        """Call ``callback()`` (on the event loop) once ``camera_id`` is removed; returns
        the function that stops watching."""
        self.watchers.setdefault(camera_id, set()).add(callback)

        def unwatch() -> None:
            callbacks = self.watchers.get(camera_id)
            if callbacks is not None:
                callbacks.discard(callback)
                if not callbacks:
                    del self.watchers[camera_id]

        return unwatch


_STATES = ("connecting", "live", "behind", "reconnecting", "stopped", "error")


class LiveCollector:
    """Prometheus series read from the live state at each scrape: per source its state and
    frame counters, and the events dropped for slow consumers."""

    def __init__(self, live: Live) -> None:
        self.live = live

    def collect(self) -> Iterator[Metric]:
        state = GaugeMetricFamily("mohe_source_state", "1 for the state a camera's pulled "
                                  "source is in", labels=["camera", "state"])
        frames = CounterMetricFamily("mohe_source_frames", "Frames of a pulled source by "
                                     "what became of them", labels=["camera", "outcome"])
        reconnects = CounterMetricFamily("mohe_source_reconnects", "Reconnect attempts of a "
                                         "pulled source", labels=["camera"])
        for worker in self.live.supervisor.manager.workers():
            status = worker.status
            shown = status.as_dict()["state"]
            for name in _STATES:
                state.add_metric([worker.camera_id, name], float(shown == name))
            for outcome, count in (("read", status.frames_read),
                                   ("measured", status.frames_measured),
                                   ("skipped", status.frames_skipped),
                                   ("refused", status.frames_refused)):
                frames.add_metric([worker.camera_id, outcome], count)
            reconnects.add_metric([worker.camera_id], status.reconnects)
        dropped = CounterMetricFamily("mohe_events_dropped", "Events dropped for consumers "
                                      "that fell behind", labels=["consumer"])
        dropped.add_metric(["websocket"], self.live.hub.dropped_total)
        if self.live.mqtt is not None:
            dropped.add_metric(["mqtt"], self.live.mqtt.dropped)
        consumers = GaugeMetricFamily("mohe_event_consumers", "Open WS /events connections",
                                      value=self.live.hub.consumers)
        yield from (state, frames, reconnects, dropped, consumers)


def build_live(service: MeasureService, settings: Settings) -> Live:
    """Attach events, history and sources to ``service`` (sources start with `start`)."""
    hub = EventHub(settings.events_queue)
    recorder = EventRecorder(hub, history=settings.track_history)
    service.add_listener(recorder.listener)
    plain_trackers = service.tracker_factory
    service.tracker_factory = recorder.tracking(plain_trackers)
    manager = SourceManager(
        backend=settings.source_backend, timeout_s=settings.source_timeout_s,
        backoff=Backoff(max_s=settings.source_retry_max_s), max_sources=settings.max_sources,
        policy=SourcePolicy.from_settings(settings),
    )
    mqtt = None
    if settings.mqtt_url:
        mqtt = MqttBridge(settings.mqtt_url, prefix=settings.mqtt_topic_prefix)
        hub.add_sink(mqtt)
    supervisor = SourceSupervisor(service, manager, recorder, plain_trackers)
    live = Live(hub, recorder, supervisor, mqtt)
    service.metrics.registry.register(LiveCollector(live))
    return live


@dataclass(frozen=True)
class Changed(Generic[T]):
    """What a change gave: ``write``'s result, the reload's report, and the cameras as the
    reload left them (before any later change)."""

    result: T
    report: LoadReport
    cameras: Mapping[str, CameraEntry]


async def change(live: Live, service: MeasureService, write: Callable[[], T]) -> Changed[T]:
    """Run ``write`` (a change to the calibrations folder, on a worker thread), then read the
    folder again (on a worker thread too: sessions load off the event loop) and start or
    stop sources to match: one change at a time, whoever asks. A ``write`` that raises
    changes nothing and reloads nothing. A caller that goes away (a client disconnecting)
    does not stop a change half-way."""
    task = asyncio.ensure_future(_change(live, service, write))
    task.add_done_callback(_retrieve)
    return await asyncio.shield(task)


async def reload(live: Live, service: MeasureService) -> LoadReport:
    """Read the calibrations folder again and start/stop sources to match (one at a time)."""
    return (await change(live, service, _nothing)).report


def _nothing() -> None:
    return None


def _retrieve(task: asyncio.Future[Any]) -> None:
    if not task.cancelled():
        task.exception()  # looked at: a change whose caller left still logs nothing twice


async def _change(live: Live, service: MeasureService, write: Callable[[], T]) -> Changed[T]:
    async with live.reloading:
        shared = live.shared
        snapshot = await shared.begin() if shared is not None else None
        result = await asyncio.to_thread(write)
        if shared is not None:
            await shared.commit(snapshot)
        report = await asyncio.to_thread(service.reload)
        cameras = service.cameras  # replaced, never changed in place, by a reload
        await live.supervisor.sync()
    for camera_id in report.removed:
        live.recorder.forget(camera_id)
        for callback in list(live.watchers.get(camera_id, ())):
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


def watch_sighup(live: Live, service: MeasureService) -> bool:
    """Reload on SIGHUP; False where signals cannot be handled (not the main thread)."""
    loop = asyncio.get_running_loop()

    def on_hup() -> None:
        task = loop.create_task(reload(live, service))
        task.add_done_callback(_log_reload_failure)

    try:
        loop.add_signal_handler(signal.SIGHUP, on_hup)
    except (NotImplementedError, RuntimeError, ValueError):
        return False
    return True


def _log_reload_failure(task: asyncio.Task[LoadReport]) -> None:
    if not task.cancelled() and task.exception() is not None:
        log.error("reload on SIGHUP failed: %s", task.exception())


async def close(live: Live) -> None:
    """Stop every source, end the event consumers, say offline on MQTT."""
    with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
        asyncio.get_running_loop().remove_signal_handler(signal.SIGHUP)
    await live.supervisor.stop_all()
    live.hub.close()
    if live.mqtt is not None:
        await asyncio.to_thread(live.mqtt.close)


def live_of(conn: HTTPConnection) -> Live:
    """The app's Live (set by the lifespan)."""
    live: Live = conn.app.state.live
    return live

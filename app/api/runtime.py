"""What runs beside the request path: events, history, pulled sources and MQTT.

`build_runtime` joins them to a `MeasureService`: the recorder listens to every measured
frame and wraps every stream's tracker; the supervisor starts each camera's source; the MQTT
bridge, when ``MOHE_MQTT_URL`` is set, is one more consumer of the events. Cameras change at
run time through `app.api.changes`.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Protocol

from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from starlette.requests import HTTPConnection

from app.core.config import Settings
from app.events.hub import EventHub
from app.events.mqtt import MqttBridge
from app.events.recorder import EventRecorder
from app.pipeline.service import MeasureService
from app.sources.manager import SourceManager
from app.sources.policy import SourcePolicy
from app.sources.supervisor import SourceSupervisor
from app.sources.worker import Backoff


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
class Runtime:
    """The service's event hub, history recorder, source supervisor and MQTT bridge."""

    hub: EventHub
    recorder: EventRecorder
    supervisor: SourceSupervisor
    mqtt: MqttBridge | None = None
    reloading: asyncio.Lock = field(default_factory=asyncio.Lock)
    #: Told when their camera is removed (open /stream connections), by camera id.
    watchers: dict[str, set[Callable[[], None]]] = field(default_factory=dict)
    #: Called with a camera's id once it is removed: what else keeps state per camera.
    forgetters: list[Callable[[str], None]] = field(default_factory=list)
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


class RuntimeCollector:
    """Prometheus series read from the runtime at each scrape: per source its state and
    frame counters, and the events dropped for slow consumers."""

    def __init__(self, runtime: Runtime) -> None:
        self.runtime = runtime

    def collect(self) -> Iterator[Metric]:
        state = GaugeMetricFamily("mohe_source_state", "1 for the state a camera's pulled "
                                  "source is in", labels=["camera", "state"])
        frames = CounterMetricFamily("mohe_source_frames", "Frames of a pulled source by "
                                     "what became of them", labels=["camera", "outcome"])
        reconnects = CounterMetricFamily("mohe_source_reconnects", "Reconnect attempts of a "
                                         "pulled source", labels=["camera"])
        for worker in self.runtime.supervisor.manager.workers():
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
        dropped.add_metric(["websocket"], self.runtime.hub.dropped_total)
        if self.runtime.mqtt is not None:
            dropped.add_metric(["mqtt"], self.runtime.mqtt.dropped)
        consumers = GaugeMetricFamily("mohe_event_consumers", "Open WS /events connections",
                                      value=self.runtime.hub.consumers)
        yield from (state, frames, reconnects, dropped, consumers)


def build_runtime(service: MeasureService, settings: Settings) -> Runtime:
    """Attach events, history and sources to ``service`` (sources start with `start`)."""
    hub = EventHub(settings.events_queue)
    recorder = EventRecorder(hub, history=settings.track_history)
    service.add_listener(recorder.listener)
    plain_trackers = service.tracker_factory
    service.tracker_factory = recorder.tracking(plain_trackers)
    manager = SourceManager(
        backend=settings.source_backend, timeout_s=settings.source_timeout_s,
        backoff=Backoff(max_s=settings.source_retry_max_s), max_sources=settings.max_sources,
        policy=SourcePolicy.from_settings(settings), nice=settings.background_nice,
    )
    mqtt = None
    if settings.mqtt_url:
        mqtt = MqttBridge(settings.mqtt_url, prefix=settings.mqtt_topic_prefix,
                          replica_id=settings.replica_id if settings.redis_url else None)
        hub.add_sink(mqtt)
    supervisor = SourceSupervisor(service, manager, recorder, plain_trackers)
    runtime = Runtime(hub, recorder, supervisor, mqtt)
    runtime.forgetters.append(service.metrics.forget)  # a removed camera's series
    service.metrics.registry.register(RuntimeCollector(runtime))
    return runtime


async def close_runtime(runtime: Runtime) -> None:
    """Stop every source, end the event consumers, say offline on MQTT."""
    await runtime.supervisor.stop_all()
    runtime.hub.close()
    if runtime.mqtt is not None:
        await asyncio.to_thread(runtime.mqtt.close)


def runtime_of(conn: HTTPConnection) -> Runtime:
    """The app's Runtime (set by the lifespan)."""
    runtime: Runtime = conn.app.state.runtime
    return runtime

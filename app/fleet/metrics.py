"""The fleet's counters, as plain attributes and (given a registry) Prometheus series:
``mohe_owned_cameras{replica}``, ``mohe_lease_events_total{event}``, ``mohe_redis_up``."""

from __future__ import annotations

from collections import Counter as Tally
from typing import Literal

from prometheus_client import CollectorRegistry, Counter, Gauge

LeaseEvent = Literal["acquired", "renewed", "lost", "released"]
LEASE_EVENTS: tuple[LeaseEvent, ...] = ("acquired", "renewed", "lost", "released")


class FleetMetrics:
    """What a replica reports about its leases and its Redis connection."""

    def __init__(self, replica_id: str, registry: CollectorRegistry | None = None) -> None:
        self.replica_id = replica_id
        self.events: Tally[str] = Tally()
        self.owned = 0
        self.redis_up = False
        self._owned: Gauge | None = None
        self._events: Counter | None = None
        self._up: Gauge | None = None
        if registry is not None:
            self._owned = Gauge(
                "mohe_owned_cameras", "Cameras whose lease this replica holds", ["replica"],
                registry=registry,
            )
            self._events = Counter(
                "mohe_lease_events", "Camera lease events (acquired, renewed, lost, released)",
                ["event"], registry=registry,
            )
            self._up = Gauge(
                "mohe_redis_up", "1 while this replica reaches Redis", registry=registry
            )
            for event in LEASE_EVENTS:
                self._events.labels(event=event)
            self._owned.labels(replica=replica_id).set(0)
            self._up.set(0)

    def lease_event(self, event: LeaseEvent, n: int = 1) -> None:
        if n <= 0:
            return
        self.events[event] += n
        if self._events is not None:
            self._events.labels(event=event).inc(n)

    def set_owned(self, n: int) -> None:
        self.owned = n
        if self._owned is not None:
            self._owned.labels(replica=self.replica_id).set(n)

    def set_redis_up(self, up: bool) -> None:
        self.redis_up = up
        if self._up is not None:
            self._up.set(1 if up else 0)

"""Everything one replica needs from the fleet, built from the settings in one call.

The service (sources, events, API) wires itself to a :class:`FleetNode` when
``MOHE_REDIS_URL`` is set; without it there is no node and nothing changes.
"""

from __future__ import annotations

from dataclasses import dataclass

import redis.asyncio as aioredis
from prometheus_client import CollectorRegistry

from app.core.config import Settings
from app.fleet.client import connect, default_replica_id
from app.fleet.events import EVENTS_CAP, EventPublisher
from app.fleet.history import SourceStatus, TrackHistory
from app.fleet.metrics import FleetMetrics
from app.fleet.placement import Rules
from app.fleet.replica import CameraSource, OnAcquire, OnLose, Replica
from app.fleet.store import ProfileStore
from app.fleet.tickets import TicketBook

#: A holder stops this long before its lease would lapse unrenewed.
LEASE_MARGIN_S = 2.0
#: Cameras the fleet moves from a live holder per round (a round is (TTL - 2 s) / 3): with
#: TTL 10, a replica joining 3 others with 500 cameras has its 125 in about 85 s.
MOVES_PER_ROUND = 4


@dataclass
class FleetNode:
    """This replica's handles on the shared state."""

    replica_id: str
    client: aioredis.Redis
    replica: Replica
    profiles: ProfileStore
    tickets: TicketBook
    events: EventPublisher
    history: TrackHistory
    status: SourceStatus
    metrics: FleetMetrics

    @classmethod
    def from_settings(
        cls,
        settings: Settings,
        cameras: CameraSource,
        on_acquire: OnAcquire,
        on_lose: OnLose,
        *,
        registry: CollectorRegistry | None = None,
        events_cap: int = EVENTS_CAP,
        ticket_ttl_s: float = 30.0,
    ) -> FleetNode:
        """The node for ``settings`` (which must have ``redis_url``). ``cameras`` lists the
        ids of the profiles with a source; the callbacks start and stop their pulling."""
        if not settings.redis_url:
            raise ValueError("fleet mode needs MOHE_REDIS_URL")
        rid = settings.replica_id or default_replica_id()
        client = connect(settings.redis_url)
        ttl = settings.lease_ttl_s
        metrics = FleetMetrics(rid, registry)
        replica = Replica(
            client, rid, cameras, on_acquire, on_lose,
            ttl_s=ttl, margin_s=LEASE_MARGIN_S,
            rules=Rules(cap=settings.max_cameras, hold_off_s=2 * ttl, max_moves=MOVES_PER_ROUND),
            metrics=metrics,
        )
        return cls(
            replica_id=rid,
            client=client,
            replica=replica,
            profiles=ProfileStore(client),
            tickets=TicketBook(client, ttl_s=ticket_ttl_s),
            events=EventPublisher(client, rid, cap=events_cap),
            history=TrackHistory(client, limit=settings.track_history),
            status=SourceStatus(client, ttl_s=ttl),
            metrics=metrics,
        )

    def ready(self) -> bool:
        """For ``/readyz``: Redis answered the last round."""
        return self.replica.redis_up

    async def start(self) -> None:
        await self.replica.start()

    async def stop(self) -> None:
        """SIGTERM: stop every camera, release the leases, leave; then close the client."""
        await self.replica.stop(release=True)
        await self.client.aclose()

"""Every replica's events in one capped Redis stream.

A replica publishes its own cameras' events (``XADD MAXLEN ~``), each stamped with its
``owner`` (the replica id) and the lease ``epoch``; an :class:`EventReader` on any replica
yields every replica's events in stream order, so ``/events`` anywhere carries every camera.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import orjson
import redis.asyncio as aioredis

from app.fleet.client import DEFAULT_PREFIX, REDIS_DOWN, reraise_if_cancelled, stream_entries


def events_key(prefix: str = DEFAULT_PREFIX) -> str:
    return f"{prefix}:events"


@dataclass(frozen=True)
class FleetEvent:
    """One event as read back: its stream id (for resuming) and its fields."""

    id: str
    data: dict[str, Any]


#: The events stream's length cap (``XADD MAXLEN ~``), fleet-wide, unless a replica is given one.
EVENTS_CAP = 10_000


class EventPublisher:
    """Publishes this replica's events, capped at about ``cap`` entries fleet-wide."""

    def __init__(
        self,
        client: aioredis.Redis,
        owner: str,
        *,
        cap: int = EVENTS_CAP,
        prefix: str = DEFAULT_PREFIX,
    ) -> None:
        if cap < 1:
            raise ValueError(f"the events stream cap must be at least 1, got {cap}")
        self.client = client
        self.owner = owner
        self.cap = cap
        self.key = events_key(prefix)

    def _fields(self, event: Mapping[str, Any], epoch: int | None) -> dict[str, bytes]:
        stamped = {**event, "owner": self.owner}
        if epoch is not None:
            stamped["epoch"] = epoch
        return {"e": orjson.dumps(stamped)}

    async def publish(self, event: Mapping[str, Any], *, epoch: int | None = None) -> str:
        """Add one event (stamped with owner and epoch); its stream id."""
        entry = await self.client.xadd(
            self.key, self._fields(event, epoch),  # type: ignore[arg-type]
            maxlen=self.cap, approximate=True,
        )
        return str(entry)

    async def publish_many(self, events: Iterable[tuple[Mapping[str, Any], int | None]]) -> int:
        """Add several ``(event, epoch)`` in one round trip; how many."""
        n = 0
        async with self.client.pipeline(transaction=False) as pipe:
            for event, epoch in events:
                pipe.xadd(
                    self.key, self._fields(event, epoch),  # type: ignore[arg-type]
                    maxlen=self.cap, approximate=True,
                )
                n += 1
            if n:
                await pipe.execute()
        return n


class EventReader:
    """Yields every replica's events from ``since`` on (``$``: from now; an id: after it).

    Survives Redis restarts: it waits and goes on after the last id it yielded."""

    def __init__(
        self,
        client: aioredis.Redis,
        *,
        since: str = "$",
        block_ms: int = 1000,
        prefix: str = DEFAULT_PREFIX,
        retry_s: float = 0.5,
    ) -> None:
        self.client = client
        self.key = events_key(prefix)
        self.last = since
        self.block_ms = block_ms
        self.retry_s = retry_s

    async def _start(self) -> None:
        if self.last == "$":
            tail = await self.client.xrevrange(self.key, count=1)
            self.last = str(tail[0][0]) if tail else "0-0"

    def __aiter__(self) -> AsyncIterator[FleetEvent]:
        return self._iterate()

    async def _iterate(self) -> AsyncIterator[FleetEvent]:
        while True:
            try:
                await self._start()
                reply = await self.client.xread(
                    {self.key: self.last}, block=self.block_ms, count=500
                )
            except REDIS_DOWN:
                reraise_if_cancelled()
                await asyncio.sleep(self.retry_s)
                continue
            for entry_id, fields in stream_entries(reply):
                self.last = entry_id
                try:
                    data = orjson.loads(fields.get("e", "{}"))
                except orjson.JSONDecodeError:
                    continue
                if isinstance(data, dict):
                    yield FleetEvent(entry_id, data)

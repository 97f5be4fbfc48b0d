"""Fan-out of service events to WebSocket consumers and sinks (MQTT), never to memory.

Every consumer has its own bounded queue: when it is full, the oldest event is dropped and
counted, so a slow consumer loses old events instead of growing the service's memory, and a
fast one is not held back by it. `publish` may be called from any thread; delivery happens
on the event loop the hub is bound to.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
from collections import deque
from collections.abc import Callable
from typing import Any

log = logging.getLogger("mohe.events")

Event = dict[str, Any]
Sink = Callable[[Event], None]


class Subscription:
    """One consumer's bounded queue of events, optionally of one camera only."""

    def __init__(self, camera: str | None, maxsize: int) -> None:
        self.camera = camera
        self.maxsize = maxsize
        self.dropped = 0
        self._queue: deque[Event] = deque()
        self._ready = asyncio.Event()
        self.closed = False

    def offer(self, event: Event) -> bool:
        """Queue ``event`` (on the loop thread); False when it pushed out an older one."""
        if self.camera is not None and event.get("camera") != self.camera:
            return True
        kept = True
        if len(self._queue) >= self.maxsize:
            self._queue.popleft()
            self.dropped += 1
            kept = False
        self._queue.append(event)
        self._ready.set()
        return kept

    def close(self) -> None:
        self.closed = True
        self._ready.set()

    async def get(self) -> Event | None:
        """The oldest queued event, waiting for one; None once closed."""
        while not self._queue:
            if self.closed:
                return None
            self._ready.clear()
            await self._ready.wait()
        return self._queue.popleft()


class EventHub:
    """Publishes events to subscriptions (bounded, per consumer) and to sinks.

    queue_size: events a consumer may fall behind by before the oldest are dropped.
    """

    def __init__(self, queue_size: int = 256) -> None:
        if queue_size < 1:
            raise ValueError(f"queue_size must be ≥ 1, got {queue_size}")
        self.queue_size = queue_size
        self.dropped_total = 0
        self._subscriptions: set[Subscription] = set()
        self._sinks: list[Sink] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._loop_thread: int | None = None

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        """Deliver on ``loop`` (the server's); call from that loop's thread."""
        self._loop = loop
        self._loop_thread = threading.get_ident()

    def subscribe(self, camera: str | None = None) -> Subscription:
        """A new consumer (on the loop thread); every event, or one camera's only."""
        sub = Subscription(camera, self.queue_size)
        self._subscriptions.add(sub)
        return sub

    def unsubscribe(self, sub: Subscription) -> None:
        self._subscriptions.discard(sub)
        sub.close()

    def add_sink(self, sink: Sink) -> None:
        """Call ``sink(event)`` for every event, on the loop thread; it must not block."""
        self._sinks.append(sink)

    @property
    def consumers(self) -> int:
        return len(self._subscriptions)

    def publish(self, event: Event) -> None:
        """Send ``event`` to every consumer and sink; safe from any thread."""
        loop = self._loop
        if loop is None or threading.get_ident() == self._loop_thread:
            self._fan_out(event)
            return
        # RuntimeError: the loop has closed, the service is shutting down.
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(self._fan_out, event)

    def close(self) -> None:
        """End every subscription (their consumers see None)."""
        for sub in list(self._subscriptions):
            self.unsubscribe(sub)

    def _fan_out(self, event: Event) -> None:
        for sub in list(self._subscriptions):
            if not sub.offer(event):
                self.dropped_total += 1
        for sink in self._sinks:
            try:
                sink(event)
            except Exception:
                log.exception("event sink %r failed", sink)

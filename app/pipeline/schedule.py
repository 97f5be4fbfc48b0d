"""Who gets the next admission slot: client requests before pulled source frames.

The service admits a bounded number of frames at once (decoding or in the detector). Two
kinds of frame compete for those slots:

* ``client`` — an ``/estimate`` request or a ``/stream`` frame, someone waiting for it;
* ``source`` — a frame a pulled source (a camera the service reads itself) measures; each
  source has at most one frame waiting or admitted at a time (its pull loop measures one
  frame, then asks its camera for the newest one).

`FrameScheduler` serves waiting clients first, so a client request is admitted before any
source frame queued ahead of it, and waits at most for the frames already admitted. Two
bounds keep both kinds going:

* source frames hold at most ``source_slots`` slots at once (fewer than the slots): a
  client arriving while every source is busy finds a slot free, or one held by another
  client, and its detector run shares the cores with fewer source frames;
* after ``client_burst`` clients in a row admitted while a source frame waited, the next
  slot goes to the oldest waiting source frame: a flood of client frames slows the sources
  (they report ``behind``) but never stops them. A client thus waits behind at most one
  source frame admitted out of turn, never behind one frame per source.

Waiting clients are served fairly between the addresses they come from (`CLIENT`, set
by the API for each request and stream): the next client slot goes to the waiting frame
whose address holds the fewest slots now, then to the address admitted least recently,
then in arrival order. A client thus waits behind at most one frame per other address,
however many requests or streams one address keeps waiting. Source frames are served in
arrival order. Everything here runs on the event loop.

Who gets the CPU: source frames (and their sources' reading and decoding), and the decoding
of frames over 4K UHD, run on threads of their own at a lower OS priority
(`lower_this_thread`, ``MOHE_BACKGROUND_NICE`` steps), so that an ordinary client frame's
threads are run first when both want a core.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import os
import sys
import threading
from collections import Counter, deque
from collections.abc import AsyncIterator
from concurrent.futures import ThreadPoolExecutor
from contextvars import ContextVar
from typing import Literal

Origin = Literal["client", "source"]

#: The address of the client a frame is measured for (None: no client address, e.g. the
#: CLI); the API sets it per request and stream, `FrameScheduler` shares slots by it.
CLIENT: ContextVar[str | None] = ContextVar("mohe_client_address", default=None)

log = logging.getLogger("mohe")


def thread_nice(native_id: int | None = None) -> int:
    """The nice value of a thread (default: the calling one); 0 where threads have none."""
    if sys.platform != "linux":
        return 0
    return os.getpriority(os.PRIO_PROCESS, native_id or threading.get_native_id())


def lower_this_thread(steps: int) -> bool:
    """Run the calling thread ``steps`` nice steps below the service (its main thread; at
    most 19), whatever it inherited; True when set. On Linux a thread's nice value is its
    own and the threads it starts inherit it (a pool's threads are started by whichever
    thread first submits to it); an unprivileged process cannot raise it back, so only a
    thread that does background work and nothing else is lowered. Elsewhere (and for 0
    steps) a no-op."""
    if steps <= 0 or sys.platform != "linux":
        return False
    try:
        service = os.getpriority(os.PRIO_PROCESS, os.getpid())
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), min(19, service + steps))
    except OSError as exc:
        log.warning("could not lower a background thread's priority: %s", exc)
        return False
    return True


def prestart(executor: ThreadPoolExecutor, workers: int) -> ThreadPoolExecutor:
    """Start all ``workers`` threads of ``executor`` now, from the calling thread: a pool
    starts a thread from whichever thread submits to it, and the new thread inherits that
    one's priority, so a frame handed on from a lower-priority thread would otherwise leave
    a client pool with a lower-priority thread for good."""
    barrier = threading.Barrier(workers + 1)
    for _ in range(workers):
        executor.submit(barrier.wait)
    barrier.wait()
    return executor


def background_executor(workers: int, name: str, steps: int) -> ThreadPoolExecutor:
    """``workers`` threads named ``name``-N, each at ``steps`` nice steps below the
    service (`lower_this_thread`), for work no client waits for."""
    return ThreadPoolExecutor(max_workers=workers, thread_name_prefix=name,
                              initializer=lower_this_thread, initargs=(steps,))


class _Waiter:
    """A frame waiting for a slot: its future, its client address and its arrival."""

    __slots__ = ("arrival", "future", "key")

    def __init__(self, future: asyncio.Future[None], key: str | None, arrival: int) -> None:
        self.future = future
        self.key = key
        self.arrival = arrival


class FrameScheduler:
    """``slots`` frames admitted at once, of which at most ``source_slots`` from sources
    (default ``slots - 2``, at least one: with the service's inference workers + 1 slots,
    source frames take at most all workers but one, and a client's frame shares the
    detector with at most that many source frames).

    ``client_burst``: clients admitted in a row, while a source frame waits, before that
    source frame gets the next slot.
    """

    def __init__(self, slots: int, source_slots: int | None = None, *,
                 client_burst: int = 4) -> None:
        if slots < 1:
            raise ValueError(f"slots must be at least 1, got {slots}")
        self.slots = slots
        self.source_slots = max(1, min(slots, source_slots if source_slots is not None
                                       else slots - 2))
        self.client_burst = max(1, client_burst)
        self.admitted: dict[Origin, int] = {"client": 0, "source": 0}
        #: Admissions in order (``client`` / ``source``), the last 256: what tests look at.
        self.history: deque[Origin] = deque(maxlen=256)
        #: The address of each client frame admitted, in order, the last 256.
        self.clients: deque[str | None] = deque(maxlen=256)
        self._waiting: dict[Origin, deque[_Waiter]] = {"client": deque(), "source": deque()}
        self._clients_in_row = 0
        #: Client slots held now, and the last admission, per client address.
        self._held: Counter[str | None] = Counter()
        self._last: dict[str | None, int] = {}
        self._ticks = itertools.count()

    def waiting(self, origin: Origin) -> int:
        """Frames of ``origin`` waiting for a slot."""
        return sum(not w.future.done() for w in self._waiting[origin])

    @contextlib.asynccontextmanager
    async def slot(self, origin: Origin, key: str | None = None) -> AsyncIterator[None]:
        """Hold one admission slot for a frame of ``origin`` (waiting for it if need be);
        ``key``: the client address it is shared fairly by (default `CLIENT`'s)."""
        key = key if key is not None else CLIENT.get()
        await self._acquire(origin, key)
        try:
            yield
        finally:
            self._release(origin, key)

    def _free(self, origin: Origin) -> bool:
        if sum(self.admitted.values()) >= self.slots:
            return False
        return origin == "client" or self.admitted["source"] < self.source_slots

    async def _acquire(self, origin: Origin, key: str | None) -> None:
        queue = self._waiting[origin]
        if not self.waiting("client") and not queue and self._free(origin):
            self._admit(origin, key)
            return
        future: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        waiter = _Waiter(future, key, next(self._ticks))
        queue.append(waiter)
        self._grant()
        try:
            await future
        except asyncio.CancelledError:
            if future.done() and not future.cancelled():
                self._release(origin, key)  # granted as the caller went away: pass it on
            else:
                with contextlib.suppress(ValueError):
                    queue.remove(waiter)
                self._grant()
            raise

    def _admit(self, origin: Origin, key: str | None) -> None:
        self.admitted[origin] += 1
        self.history.append(origin)
        if origin == "client":
            self.clients.append(key)
            self._held[key] += 1
            self._last[key] = next(self._ticks)

    def _release(self, origin: Origin, key: str | None) -> None:
        self.admitted[origin] -= 1
        if origin == "client":
            self._held[key] -= 1
            if self._held[key] <= 0:
                del self._held[key]
                if not any(w.key == key for w in self._waiting["client"]):
                    self._last.pop(key, None)  # nothing of it left: nothing to remember
        self._grant()

    def _next_client(self) -> _Waiter:
        """The waiting client frame whose address holds the fewest slots, then was admitted
        least recently, then arrived first."""
        return min(self._waiting["client"], key=lambda w: (
            self._held[w.key], self._last.get(w.key, -1), w.arrival))

    def _next(self) -> Origin | None:
        """Which kind the next free slot goes to, None when no waiter can have one now."""
        clients, sources = self._waiting["client"], self._waiting["source"]
        for gone in [w for w in clients if w.future.done()]:
            clients.remove(gone)  # cancelled while waiting
        while sources and sources[0].future.done():
            sources.popleft()
        source_ok = bool(sources) and self._free("source")
        if clients and self._free("client"):
            if source_ok and self._clients_in_row >= self.client_burst:
                return "source"
            return "client"
        return "source" if source_ok else None

    def _grant(self) -> None:
        while (origin := self._next()) is not None:
            queue = self._waiting[origin]
            if origin == "client":
                waiter = self._next_client()
                queue.remove(waiter)
                # Only clients admitted while a source frame waits count towards its turn.
                self._clients_in_row = self._clients_in_row + 1 if self._waiting["source"] else 0
            else:
                waiter = queue.popleft()
                self._clients_in_row = 0
            self._admit(origin, waiter.key)
            waiter.future.set_result(None)

"""Fleet mode (``MOHE_REDIS_URL``): the service wired to :class:`app.fleet.node.FleetNode`.

- **Profiles**: Redis is the store. The service reads its cameras from a private folder that
  mirrors Redis (a temporary folder per process); ``MOHE_CALIBRATIONS`` only seeds an empty
  Redis. Every change (``PUT``, ``DELETE``, reload, a saved ROI or calibration) runs through
  :func:`app.api.changes.change` as in one process, and what it wrote to the mirror is
  published to Redis before the cameras reload; a :class:`ProfileWatcher` on every replica
  reads Redis again after a change anywhere. While Redis is away a change answers 503 and
  the cameras keep the profiles they have.
- **Sources**: a camera's pulled source runs only on the replica holding its lease, and
  each frame is measured only while the lease is valid (:meth:`Replica.may_measure`).
- **Status**: the owner writes each camera's source status to Redis; ``GET /cameras`` on any
  replica shows the lease holder as ``owner`` and the status it last wrote.
- **Events**: each replica adds its own events (stamped ``owner`` and the lease ``epoch``)
  to one capped Redis stream, and every replica's ``/events`` reads that stream, so it
  carries every camera. A new owner emits ``handover``. MQTT gets only this replica's
  own events, stamped like the stream's, so each is published once; the MQTT client id
  is the replica id, with its own status topic and last will.
- **Tickets**: ``/ws-ticket`` tickets live in Redis, so a browser's socket may reach any
  replica; each is redeemed once (``GETDEL``). While Redis is away issuing and redeeming
  answer 503 ``ticket_store_unavailable``.
- Every response carries ``X-Mohe-Replica``; ``/readyz`` is 503 while Redis is unreachable.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import shutil
import tempfile
import time
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from starlette.requests import HTTPConnection
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.api.changes import change
from app.api.runtime import Runtime
from app.api.tickets import TicketStoreUnavailable
from app.core.config import Settings
from app.core.errors import MoheError
from app.events.hub import Event, EventHub
from app.events.tracks import TRACK_COLUMNS
from app.fleet.client import REDIS_DOWN, default_replica_id
from app.fleet.events import EVENTS_CAP, EventReader
from app.fleet.node import FleetNode
from app.fleet.replica import LoseReason
from app.fleet.store import Change, ProfileStore, ProfileWatcher
from app.fleet.tickets import TicketBook
from app.pipeline.service import MeasureService
from app.sources.supervisor import SOURCE_STREAM

log = logging.getLogger("mohe.fleet")

#: Mirror folder → the seed folder it was made from (MOHE_CALIBRATIONS as given).
_SEEDS: dict[Path, Path] = {}
#: How long a change waits for Redis before answering 503.
REDIS_WAIT_S = 2.0
#: Own events held for the stream while Redis is away (the oldest go first).
FORWARD_BACKLOG = 2000


class StoreUnavailable(MoheError):
    """The shared profile store (Redis) cannot be reached: nothing was changed (503)."""

    status = 503
    code = "store_unavailable"


def fleet_settings(settings: Settings) -> Settings:
    """The settings a fleet replica runs with: its cameras read from a private mirror of
    the Redis store (first filled with the seed folder's profiles, so the service starts
    with them), file sources still allowed where the seed folder's settings allowed them,
    and a fixed replica id. Unchanged without ``MOHE_REDIS_URL`` (or when already done)."""
    if not settings.redis_url or settings.calibrations in _SEEDS:
        return settings
    seed = settings.calibrations
    mirror = Path(tempfile.mkdtemp(prefix="mohe-profiles-")).resolve()
    if seed.is_dir():
        for path in sorted(seed.glob("*.json")):
            shutil.copyfile(path, mirror / path.name)
    _SEEDS[mirror] = seed
    return settings.model_copy(update={
        "calibrations": mirror,
        "source_dirs": list(settings.source_folders),
        "replica_id": settings.replica_id or default_replica_id(),
    })


def seed_folder(settings: Settings) -> Path:
    """The folder that seeds an empty store (MOHE_CALIBRATIONS as the operator gave it)."""
    return _SEEDS.get(settings.calibrations, settings.calibrations)


def read_texts(folder: Path) -> dict[str, str]:
    """Every ``*.json`` profile of ``folder``: id → text."""
    out = {}
    for path in sorted(folder.glob("*.json")):
        with contextlib.suppress(OSError, UnicodeDecodeError):
            out[path.stem] = path.read_text(encoding="utf-8")
    return out


def write_texts(folder: Path, texts: Mapping[str, str]) -> None:
    """Make ``folder``'s ``*.json`` profiles exactly ``texts`` (each file replaced whole)."""
    current = read_texts(folder)
    for camera_id, text in texts.items():
        if current.get(camera_id) != text and "/" not in camera_id and camera_id[:1] != ".":
            tmp = folder / f".{camera_id}.json.tmp"
            tmp.write_text(text, encoding="utf-8")
            tmp.replace(folder / f"{camera_id}.json")
    for camera_id in current:
        if camera_id not in texts:
            with contextlib.suppress(FileNotFoundError):
                (folder / f"{camera_id}.json").unlink()


class FleetProfiles:
    """The mirror folder kept equal to the Redis store (`app.api.runtime.SharedProfiles`)."""

    def __init__(self, store: ProfileStore, folder: Path) -> None:
        self.store = store
        self.folder = folder
        #: The store's profiles as last mirrored (None before the first read).
        self.known: dict[str, str] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._pull_depth = 0

    async def begin(self) -> object:
        if self.known is None and not self._pulling():
            raise StoreUnavailable("the shared profiles have not been read from Redis yet; "
                                   "try again in a moment")
        try:
            async with asyncio.timeout(REDIS_WAIT_S):
                await self.store.client.ping()
        except REDIS_DOWN as exc:
            raise StoreUnavailable(f"the shared profile store (MOHE_REDIS_URL) is "
                                   f"unreachable ({type(exc).__name__}); nothing was changed, "
                                   "the cameras keep their profiles") from None
        return await asyncio.to_thread(read_texts, self.folder)

    async def commit(self, snapshot: object) -> None:
        known = self.known or {}
        after = await asyncio.to_thread(read_texts, self.folder)
        puts = {c: t for c, t in after.items() if known.get(c) != t}
        deletes = [c for c in known if c not in after]
        try:
            async with asyncio.timeout(REDIS_WAIT_S * 2):
                for camera_id, text in puts.items():
                    await self.store.put(camera_id, text)
                for camera_id in deletes:
                    await self.store.delete(camera_id)
        except REDIS_DOWN as exc:
            assert isinstance(snapshot, dict)
            await asyncio.to_thread(write_texts, self.folder, snapshot)
            raise StoreUnavailable(f"the shared profile store (MOHE_REDIS_URL) failed during "
                                   f"the change ({type(exc).__name__}); try again") from None
        self.known = {**{c: t for c, t in known.items() if c not in deletes}, **puts}

    # -- reading the store into the mirror ------------------------------------------------

    def _pulling(self) -> bool:
        return self._pull_depth > 0

    def _write_pulled(self) -> None:
        """On the change's worker thread: the store's profiles into the mirror."""
        assert self._loop is not None
        texts = asyncio.run_coroutine_threadsafe(self.store.all(), self._loop).result(
            timeout=REDIS_WAIT_S * 3)
        write_texts(self.folder, texts)
        self.known = texts

    async def pull(self, runtime: Runtime, service: MeasureService) -> None:
        """Read the whole store into the mirror and reload the cameras (one change)."""
        self._loop = asyncio.get_running_loop()
        self._pull_depth += 1
        try:
            await change(runtime, service, self._write_pulled)
        finally:
            self._pull_depth -= 1


class FleetTickets:
    """The fleet's Redis tickets (`app.api.tickets.Tickets`): any replica redeems a ticket
    once; Redis away is a 503 within `REDIS_WAIT_S`, never a hang."""

    def __init__(self, book: TicketBook) -> None:
        self.book = book

    @property
    def ttl_s(self) -> float:
        return self.book.ttl_s

    async def issue(self, route: str) -> str:
        try:
            async with asyncio.timeout(REDIS_WAIT_S):
                return await self.book.issue(route)
        except REDIS_DOWN as exc:
            raise TicketStoreUnavailable(self._away(exc, "issued")) from None

    async def redeem(self, token: str, route: str) -> bool:
        try:
            async with asyncio.timeout(REDIS_WAIT_S):
                return await self.book.redeem(token, route)
        except REDIS_DOWN as exc:
            raise TicketStoreUnavailable(self._away(exc, "checked")) from None

    @staticmethod
    def _away(exc: BaseException, done: str) -> str:
        return (f"the shared ticket store (MOHE_REDIS_URL) is unreachable "
                f"({type(exc).__name__}), so no WebSocket ticket can be {done} "
                "now; retry in a moment, or authenticate the socket with the API key header")


@dataclass
class FleetWiring:
    """This replica's node, profile mirror and background tasks."""

    node: FleetNode
    profiles: FleetProfiles
    runtime: Runtime
    service: MeasureService
    seed: Path
    watcher: ProfileWatcher | None = None
    #: Set after the first read of the store (the leases start then).
    synced: asyncio.Event = field(default_factory=asyncio.Event)
    _dirty: asyncio.Event = field(default_factory=asyncio.Event)
    _resync: asyncio.Event = field(default_factory=asyncio.Event)
    #: Every replica's events, read from the stream (what ``/events`` serves here).
    events_hub: EventHub = field(default_factory=EventHub)
    _outbox: deque[tuple[Event, int | None]] = field(
        default_factory=lambda: deque(maxlen=FORWARD_BACKLOG))
    _outbox_ready: asyncio.Event = field(default_factory=asyncio.Event)
    _ended: deque[tuple[str, dict[str, Any]]] = field(
        default_factory=lambda: deque(maxlen=FORWARD_BACKLOG))
    _tasks: list[asyncio.Task[None]] = field(default_factory=list)
    #: camera → the lease epoch its pulled source last measured a frame under.
    _measured_epochs: dict[str, int] = field(default_factory=dict)

    @classmethod
    def build(cls, settings: Settings, service: MeasureService, runtime: Runtime) -> FleetWiring:
        """Wire ``runtime`` to a new node (nothing runs before `start`)."""
        supervisor = runtime.supervisor

        def cameras() -> list[str]:
            return [c for c, e in service.cameras.items()
                    if e.profile is not None and e.profile.source is not None]

        resync = asyncio.Event()

        def on_acquire(camera: str, epoch: int) -> None:
            # The source starts beside the round, so a slow open never delays a renewal.
            log.info("fleet: camera %s is ours (epoch %d)", camera, epoch)
            resync.set()
            runtime.hub.publish({"type": "handover", "camera": camera, "epoch": epoch,
                              "owner": node.replica_id, "time": time.time()})

        async def on_lose(camera: str, epoch: int, why: LoseReason) -> None:
            log.info("fleet: camera %s given up (epoch %d, %s)", camera, epoch, why)
            await supervisor.sync()

        node = FleetNode.from_settings(
            settings, cameras, on_acquire, on_lose, registry=service.metrics.registry,
            events_cap=EVENTS_CAP,
        )
        measured_epochs: dict[str, int] = {}

        def may_pull(camera: str) -> bool:
            # asked before each frame: the epoch it is measured under is the one its events
            # carry, even when they are published after the lease went (its tracks' ends)
            epoch = node.replica.epoch_of(camera)
            if epoch is not None:
                measured_epochs[camera] = epoch
            return epoch is not None

        supervisor.may_pull = may_pull
        profiles = FleetProfiles(node.profiles, settings.calibrations)
        wiring = cls(node, profiles, runtime, service, seed_folder(settings), _resync=resync,
                     events_hub=EventHub(settings.events_queue),
                     _measured_epochs=measured_epochs)
        runtime.shared = profiles
        runtime.hub.add_sink(wiring._forward_soon)
        if runtime.mqtt is not None:
            runtime.mqtt.stamp = wiring._stamp
        return wiring

    @property
    def replica_id(self) -> str:
        return self.node.replica_id

    @property
    def tickets(self) -> FleetTickets:
        """The fleet's WebSocket tickets (`app.api.tickets.tickets_of`)."""
        return FleetTickets(self.node.tickets)

    def start(self, warming: asyncio.Future[None]) -> None:
        """After the warm-up: seed an empty store, follow it, read it, then take leases.
        The events flow from now on."""
        self.events_hub.bind(asyncio.get_running_loop())
        self._tasks.append(asyncio.create_task(self._forward()))
        self._tasks.append(asyncio.create_task(self._read_events()))
        self._tasks.append(asyncio.create_task(self._run(warming)))

    def _epoch_of(self, event: Event) -> int | None:
        """The lease epoch of ``event``'s camera: the one held now, or for the pulled
        source's events the one its last frame was measured under (a frame finished, or a
        track ended, just after the lease went)."""
        camera = event.get("camera")
        if not isinstance(camera, str):
            return None
        epoch = self.node.replica.epoch_of(camera)
        if epoch is None and event.get("stream") == SOURCE_STREAM:
            epoch = self._measured_epochs.get(camera)
        return epoch

    def _stamp(self, event: Event) -> Event:
        """This replica's event as the stream carries it: with ``owner`` and, for a camera
        held here, the lease ``epoch`` (for MQTT)."""
        epoch = self._epoch_of(event)
        stamped = {**event, "owner": self.replica_id}
        if epoch is not None:
            stamped["epoch"] = epoch
        return stamped

    def _forward_soon(self, event: Event) -> None:
        """A sink of the local hub (on the loop): this replica's event, for the stream."""
        camera = event.get("camera")
        epoch = self._epoch_of(event)
        self._outbox.append((event, epoch))
        self._outbox_ready.set()
        if event.get("type") == "track" and event.get("event") == "ended" and \
                isinstance(camera, str):
            track = {k: event[k] for k in TRACK_COLUMNS if k in event}
            self._ended.append((camera, {**track, "owner": self.replica_id, "epoch": epoch}))

    async def tracks(self, camera: str, local: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """The camera's open tracks here, then its ended ones from Redis (every owner's,
        latest ended first); this replica's own where Redis cannot be read."""
        try:
            async with asyncio.timeout(REDIS_WAIT_S):
                ended = await self.node.history.list(camera)
        except REDIS_DOWN:
            return local
        return [r for r in local if not r.get("ended")] + ended

    async def _forward(self) -> None:
        while True:
            await self._outbox_ready.wait()
            self._outbox_ready.clear()
            while self._ended:
                camera, track = self._ended[0]
                try:
                    await self.node.history.add(camera, track)
                except REDIS_DOWN:
                    await asyncio.sleep(0.5)
                    break
                self._ended.popleft()
            while self._outbox:
                batch = [self._outbox.popleft() for _ in range(min(500, len(self._outbox)))]
                try:
                    await self.node.events.publish_many(batch)
                except REDIS_DOWN:
                    self._outbox.extendleft(reversed(batch))  # kept, the oldest dropped
                    await asyncio.sleep(0.5)
                except Exception:
                    log.exception("fleet: publishing events failed")

    async def _read_events(self) -> None:
        async for event in EventReader(self.node.client, block_ms=1000):
            self.events_hub.publish(event.data)

    async def _run(self, warming: asyncio.Future[None]) -> None:
        with contextlib.suppress(Exception):
            await warming
        self.watcher = ProfileWatcher(self.node.profiles, self._on_change, block_ms=500)
        self.watcher.start()
        self._tasks.append(asyncio.create_task(self._puller()))
        while True:
            try:
                written = await self.node.profiles.seed_from_dir(self.seed)
                if written:
                    log.info("fleet: seeded the empty profile store with %d profile(s) "
                             "from %s", written, self.seed)
                break
            except REDIS_DOWN as exc:
                log.warning("fleet: Redis unreachable (%s); retrying", exc)
                await asyncio.sleep(1.0)
        self._dirty.set()
        await self.synced.wait()
        self._tasks.append(asyncio.create_task(self._syncer()))
        await self.node.start()
        self._tasks.append(asyncio.create_task(self._write_status()))

    async def _syncer(self) -> None:
        """Start the sources of the cameras acquired (acquisitions in a burst sync once)."""
        while True:
            await self._resync.wait()
            self._resync.clear()
            try:
                await self.runtime.supervisor.sync()
            except Exception:
                log.exception("fleet: starting the acquired cameras' sources failed")

    def _on_change(self, _change: Change) -> None:
        self._dirty.set()

    async def _puller(self) -> None:
        """Read the store again after every change (changes in a burst read it once)."""
        while True:
            await self._dirty.wait()
            self._dirty.clear()
            try:
                await self.profiles.pull(self.runtime, self.service)
            except Exception as exc:  # Redis away: the watcher reports a reload when back
                log.warning("fleet: reading the profiles from Redis failed: %s", exc)
                await asyncio.sleep(1.0)
                self._dirty.set()
                continue
            self.synced.set()
            self.node.replica.wake()

    async def _write_status(self) -> None:
        """The source status of each camera held here, for every replica's ``/cameras``."""
        replica = self.node.replica
        while True:
            try:
                for camera, epoch in replica.owned().items():
                    status = self.runtime.supervisor.status(camera) or {}
                    await self.node.status.write(camera, self.replica_id, epoch, status)
            except REDIS_DOWN:
                pass
            except Exception:
                log.exception("fleet: writing the source status failed")
            # three writes per status lifetime (the lease TTL): one may be late or lost
            await asyncio.sleep(max(0.5, self.node.status.ttl_ms / 3000))

    async def owners(
        self, cameras: Sequence[str]
    ) -> tuple[dict[str, str | None], dict[str, dict[str, Any] | None]]:
        """Each camera's lease holder and the source status its owner last wrote; this
        replica's own view where Redis cannot be read."""
        try:
            async with asyncio.timeout(REDIS_WAIT_S):
                holders = await self.node.replica.manager.holders(list(cameras))
                statuses = await self.node.status.read_many(list(cameras))
        except REDIS_DOWN:
            owned = self.node.replica.owned()
            return ({c: self.replica_id if c in owned else None for c in cameras},
                    {c: self.runtime.supervisor.status(c) for c in cameras})
        owners = {c: (who[0] if who else None) for c, who in holders.items()}
        shown: dict[str, dict[str, Any] | None] = {}
        for camera in cameras:
            if owners.get(camera) == self.replica_id:
                shown[camera] = self.runtime.supervisor.status(camera)
                continue
            written = statuses.get(camera)
            if written is not None and written.get("owner") == owners.get(camera):
                shown[camera] = {k: v for k, v in written.items()
                                 if k not in ("owner", "epoch")} or None
            else:
                shown[camera] = None
        return owners, shown

    async def stop(self) -> None:
        """SIGTERM: release every lease at once (the sources stop), then end the tasks."""
        log.info("fleet: stopping; releasing %d camera lease(s)", len(self.node.replica.leases))
        # First, so that no round acquires again while the rest shuts down, and the other
        # replicas take the cameras over at once.
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(5.0):
                await self.node.replica.release_all()
        for task in self._tasks:
            task.cancel()
        if self._tasks:
            await asyncio.wait(self._tasks, timeout=2.0)
        self._tasks.clear()
        log.info("fleet: tasks ended")
        if self.watcher is not None:
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(2.0):
                    await self.watcher.stop()
        self.events_hub.close()
        log.info("fleet: watcher ended")
        if self.runtime.mqtt is not None:  # the last replica to stop says the service is off
            self.runtime.mqtt.last_replica = await self._alone()
        with contextlib.suppress(TimeoutError):  # the leases go first, within 2 s
            async with asyncio.timeout(5.0):
                await self.node.stop()
        log.info("fleet: leases released")
        if self.profiles.folder in _SEEDS:  # the private mirror, never the seed folder
            shutil.rmtree(self.profiles.folder, ignore_errors=True)


    async def _alone(self) -> bool:
        """True when no other replica is live (False when Redis cannot tell)."""
        try:
            async with asyncio.timeout(1.0):
                view = await self.node.replica.membership.view()
        except REDIS_DOWN:
            return False
        return not set(view.ids) - {self.replica_id}


def fleet_of(conn: HTTPConnection) -> FleetWiring | None:
    """The app's fleet wiring, None in a single process."""
    wiring: FleetWiring | None = getattr(conn.app.state, "fleet", None)
    return wiring


class ReplicaHeader:
    """``X-Mohe-Replica: ID`` on every HTTP response (fleet mode)."""

    def __init__(self, app: ASGIApp, replica_id: str) -> None:
        self.app = app
        self.header = (b"x-mohe-replica", replica_id.encode("latin-1", "replace"))

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def stamped(message: Message) -> None:
            if message["type"] == "http.response.start":
                message["headers"] = [*message.get("headers", ()), self.header]
            await send(message)

        await self.app(scope, receive, stamped)

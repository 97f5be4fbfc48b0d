"""The replica's coordinator: heartbeat, plan, and hold exactly the cameras planned for it.

Each round (every ``(ttl - margin) / 3`` seconds, or at once when another replica signals a
release) the coordinator

1. heartbeats into the member set (and learns who is alive);
2. renews the leases it holds in one round trip, re-asserting those Redis lost while they
   were still valid here; a refused renewal is reported lost;
3. plans with :func:`app.fleet.placement.plan` and releases what is planned elsewhere;
4. acquires the free cameras planned for it.

The caller starts and stops the actual camera work in ``on_acquire(camera, epoch)`` and
``on_lose(camera, epoch, why)``; ``on_lose`` is always called *before* the lease is released
in Redis, so two replicas never pull one camera at once. A watchdog reports a lease lost the
moment its monotonic deadline passes, even while Redis calls hang; per frame the caller asks
:meth:`Replica.may_measure`.

While Redis is unreachable the replica keeps only the leases that are still valid on its own
clock and acquires nothing; when Redis returns, its next round re-asserts them, and a replica
that finds another holder stops the camera.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import logging
import time
from collections.abc import Awaitable, Callable, Iterable
from typing import Literal

import redis.asyncio as aioredis

from app.fleet.client import DEFAULT_PREFIX, REDIS_DOWN, reraise_if_cancelled
from app.fleet.leases import Clock, Lease, LeaseManager
from app.fleet.membership import Membership, View
from app.fleet.metrics import FleetMetrics
from app.fleet.placement import Rules, plan

log = logging.getLogger("mohe.fleet")

#: Why a camera was given up: another replica holds it now ("lost"), its lease ran past its
#: deadline here ("expired"), the plan moved it ("rebalanced"), it has no source any more
#: ("removed"), or the replica is stopping ("released").
LoseReason = Literal["lost", "expired", "rebalanced", "removed", "released"]
OnAcquire = Callable[[str, int], Awaitable[None] | None]
OnLose = Callable[[str, int, LoseReason], Awaitable[None] | None]
CameraSource = Callable[[], Iterable[str] | Awaitable[Iterable[str]]]


async def _call(fn: Callable[..., object], *args: object) -> None:
    try:
        result = fn(*args)
        if inspect.isawaitable(result):
            await result
    except Exception:
        log.exception("fleet callback %s%r failed", getattr(fn, "__name__", fn), args)


#: Redis's time (ms) and the generation key, written with that time first if Redis has none:
#: one round trip.
_GENERATION = """
local t = redis.call('TIME')
local now = tonumber(t[1]) * 1000 + math.floor(tonumber(t[2]) / 1000)
redis.call('SET', KEYS[1], tostring(now), 'NX')
return {now, redis.call('GET', KEYS[1])}
"""


class Replica:
    """One replica's share of the cameras, kept by lease."""

    def __init__(
        self,
        client: aioredis.Redis,
        replica_id: str,
        cameras: CameraSource,
        on_acquire: OnAcquire,
        on_lose: OnLose,
        *,
        ttl_s: float = 10.0,
        margin_s: float = 2.0,
        rules: Rules | None = None,
        tick_s: float | None = None,
        prefix: str = DEFAULT_PREFIX,
        metrics: FleetMetrics | None = None,
        clock: Clock = time.monotonic,
    ) -> None:
        self.client = client
        self.id = replica_id
        self.cameras = cameras
        self.on_acquire = on_acquire
        self.on_lose = on_lose
        self.rules = rules or Rules()
        self.leases: dict[str, Lease] = {}
        self.manager = LeaseManager(
            client, replica_id, ttl_s=ttl_s, margin_s=margin_s, prefix=prefix, clock=clock
        )
        self.membership = Membership(client, replica_id, ttl_s=ttl_s, prefix=prefix)
        self.metrics = metrics or FleetMetrics(replica_id)
        self.tick_s = tick_s if tick_s is not None else (ttl_s - margin_s) / 3
        self.view: View | None = None
        self.wake_channel = f"{prefix}:fleet:wake"
        self._seen_epoch: dict[str, int] = {}
        self._wake = asyncio.Event()
        self._lock = asyncio.Lock()
        self._tasks: list[asyncio.Task[None]] = []
        self._stopping = False
        self._clock = clock
        self._ttl_s = ttl_s
        #: The fleet's generation key: written once into an empty Redis. A replica that
        #: finds it gone or changed knows Redis lost its keys (a restart without
        #: persistence), so the leases its peers still hold are not in Redis yet.
        self.generation_key = f"{prefix}:fleet:generation"
        self._generation_script = client.register_script(_GENERATION)
        self._generation: str | None = None
        self._acquire_after = 0.0
        #: The cameras it held at its last good round: after a reset it may take those back.
        self._held_last: set[str] = set()

    # -- what the service asks ------------------------------------------------------------

    @property
    def redis_up(self) -> bool:
        """Whether the last round reached Redis (``/readyz``)."""
        return self.metrics.redis_up

    def owned(self) -> dict[str, int]:
        """The cameras this replica may measure now: camera → epoch."""
        return {c: lease.epoch for c, lease in self.leases.items() if lease.valid()}

    def may_measure(self, camera: str) -> bool:
        """Ask before each frame: False once the lease is lost or past its deadline."""
        lease = self.leases.get(camera)
        return lease is not None and lease.valid()

    def epoch_of(self, camera: str) -> int | None:
        lease = self.leases.get(camera)
        return lease.epoch if lease is not None and lease.valid() else None

    def wake(self) -> None:
        """Run the next round now (a profile was added or removed)."""
        self._wake.set()

    # -- lifecycle ------------------------------------------------------------------------

    async def start(self) -> None:
        """Start the round loop, the expiry watchdog and the wake-up listener."""
        self._stopping = False
        for coro in (self._loop(), self._watchdog(), self._listen()):
            self._tasks.append(asyncio.create_task(coro))

    async def stop(self, *, release: bool = True) -> None:
        """Stop the loops; with ``release`` give every camera up first (SIGTERM)."""
        self._stopping = True
        if release:
            await self.release_all()
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        self._tasks.clear()

    async def release_all(self, timeout_s: float = 2.0) -> None:
        """Stop every camera, free its lease, leave the member set, and wake the others so
        they take the cameras over at once. Cameras stop here even if Redis is away."""
        self._stopping = True
        async with self._lock:
            held = list(self.leases.values())
            self.leases.clear()
            for lease in held:
                await _call(self.on_lose, lease.camera, lease.epoch, "released")
            self.metrics.lease_event("released", len(held))
            self.metrics.set_owned(0)
            try:
                async with asyncio.timeout(timeout_s):
                    await self.manager.release_many(held)
                    await self.membership.leave()
                    await self.client.publish(self.wake_channel, self.id)
            except REDIS_DOWN:  # TimeoutError included
                log.warning("fleet: Redis unreachable while releasing; leases will lapse")

    # -- one round ------------------------------------------------------------------------

    async def step(self) -> None:
        """One round: heartbeat, renew, plan, release, acquire."""
        async with self._lock:
            if self._stopping:
                return
            await self._drop_invalid()
            try:
                await self._round()
                self.metrics.set_redis_up(True)
                self._held_last = set(self.leases)
            except REDIS_DOWN as exc:
                reraise_if_cancelled()
                if self.metrics.redis_up:
                    log.warning("fleet: Redis unreachable (%s); keeping only valid leases", exc)
                self.metrics.set_redis_up(False)
            self.metrics.set_owned(len(self.owned()))

    async def _check_generation(self) -> None:
        """Notice a Redis that lost its keys (a restart without persistence).

        The generation key holds, on Redis's clock, when it was written into an empty Redis.
        A replica that finds it changed since its last round marks it ``:reset``. For one TTL
        from its writing, a peer may still hold a lease on its own clock that Redis no longer
        names (its next round re-asserts it), so while a reset generation is younger than a
        TTL, a replica takes back only the cameras it held at its own last good round. A
        first start of the fleet (an unmarked generation) waits for nothing."""
        now, raw = await self._generation_script(keys=[self.generation_key])
        now_ms = int(now)
        text = raw.decode() if isinstance(raw, bytes) else str(raw)
        written, _, mark = text.partition(":")
        try:
            written_ms = int(written)
        except ValueError:
            written_ms, mark = now_ms, ""
        reset = mark == "reset"
        if self._generation is not None and written != self._generation:
            reset = True
            if mark != "reset":
                await self.client.set(self.generation_key, f"{written}:reset", xx=True)
        left_s = (written_ms + self._ttl_s * 1000 - now_ms) / 1000
        if reset and left_s > 0 and self._clock() + left_s > self._acquire_after:
            if self._acquire_after <= self._clock():
                log.warning("fleet: Redis lost its keys; re-asserting leases, taking back "
                            "only this replica's cameras for %.1f s", left_s)
            self._acquire_after = self._clock() + left_s
        self._generation = written

    async def _round(self) -> None:
        await self._check_generation()
        view = await self.membership.heartbeat()
        self.view = view
        cams = sorted(set(await self._camera_list()))

        held = list(self.leases.values())
        renewed = await self.manager.renew_many(held)
        for lease in held:
            if renewed.get(lease.camera):
                self.metrics.lease_event("renewed")
            else:
                await self._drop(lease, "lost")

        holders = await self.manager.holders(cams)
        holder_ids: dict[str, str | None] = {}
        for cam, who in holders.items():
            holder_ids[cam] = who[0] if who else None
            if who:
                self._seen_epoch[cam] = max(self._seen_epoch.get(cam, 0), who[1])
        for cam in self.leases:
            holder_ids[cam] = self.id
        assignment = plan(cams, view.ages_s, holder_ids, self.rules)

        wanted = set(cams)
        giving = [
            lease for cam, lease in self.leases.items() if assignment.get(cam) != self.id
        ]
        for lease in giving:
            why: LoseReason = "rebalanced" if lease.camera in wanted else "removed"
            await self._drop(lease, why)
        if giving:
            await self.manager.release_many(giving)
            self.metrics.lease_event("released", len(giving))
            await self.client.publish(self.wake_channel, self.id)

        # A lease Redis still names us for, that we gave up here (it ran past its deadline
        # while Redis was away): free it, so the camera is not stuck until it lapses.
        stale = [
            Lease(cam, self.id, who[1], self.manager.ttl_s, self.manager.margin_s, 0.0)
            for cam, who in holders.items()
            if who and who[0] == self.id and cam not in self.leases
        ]
        if stale:
            await self.manager.release_many(stale)
            for lease in stale:
                holder_ids[lease.camera] = None

        quiet = self._clock() < self._acquire_after
        for cam in cams:
            if assignment[cam] != self.id or cam in self.leases or holder_ids.get(cam):
                continue
            if quiet and cam not in self._held_last:
                continue  # a peer may still hold it on its own clock
            got = await self.manager.acquire(cam, min_epoch=self._seen_epoch.get(cam, 0))
            if got is None:
                continue
            self._seen_epoch[cam] = got.epoch
            self.leases[cam] = got
            self.metrics.lease_event("acquired")
            await _call(self.on_acquire, cam, got.epoch)

    async def _camera_list(self) -> Iterable[str]:
        got = self.cameras()
        if inspect.isawaitable(got):
            return await got
        return got

    async def _drop(self, lease: Lease, why: LoseReason) -> None:
        """Forget ``lease`` (if still current) and stop its camera."""
        if self.leases.get(lease.camera) is not lease:
            return
        del self.leases[lease.camera]
        lease.fail()
        if why in ("lost", "expired"):
            self.metrics.lease_event("lost")
        self.metrics.set_owned(len(self.leases))
        await _call(self.on_lose, lease.camera, lease.epoch, why)

    async def _drop_invalid(self) -> None:
        for lease in [x for x in self.leases.values() if not x.valid()]:
            await self._drop(lease, "expired")

    # -- background tasks -----------------------------------------------------------------

    async def _loop(self) -> None:
        while not self._stopping:
            try:
                await self.step()
            except Exception:
                log.exception("fleet round failed")
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._wake.wait(), timeout=self.tick_s)
            self._wake.clear()

    async def _watchdog(self) -> None:
        """Drop each lease the moment its deadline passes, whatever the round is waiting on."""
        while not self._stopping:
            leases = list(self.leases.values())
            now = self.manager.clock()
            soonest = min((x.deadline for x in leases), default=now + self.tick_s)
            await asyncio.sleep(min(max(0.0, soonest - now) + 0.001, self.tick_s))
            await self._drop_invalid()

    async def _listen(self) -> None:
        """Wake the round loop when another replica released cameras."""
        while not self._stopping:
            pubsub = self.client.pubsub(ignore_subscribe_messages=True)
            try:
                await pubsub.subscribe(self.wake_channel)
                while not self._stopping:
                    msg = await pubsub.get_message(timeout=1.0)
                    if msg is not None and msg.get("data") != self.id:
                        self._wake.set()
            except REDIS_DOWN:
                reraise_if_cancelled()
                await asyncio.sleep(0.5)
            finally:
                with contextlib.suppress(Exception):
                    await pubsub.aclose()

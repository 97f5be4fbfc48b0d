"""Camera ownership by lease, fenced by an epoch.

One Redis key per camera (``PREFIX:lease:CAMERA``) holds ``REPLICA/EPOCH`` with a TTL; a
second, persistent key (``PREFIX:epoch:CAMERA``) counts acquisitions. Acquire, renew and
release are Lua scripts, so each check-and-set is one atomic step on the server (the pattern
of Redis's distributed-locks documentation: set only if absent with an expiry; extend or
delete only when the value is still ours).

The epoch fences a stale holder: its token names an older epoch, so once another replica has
acquired, the stale one's renew and release change nothing. Events carry the epoch, so a
consumer can also drop a frame of epoch e that arrives after the first frame of e + 1.

A :class:`Lease` keeps its own deadline on the monotonic clock: it is valid until
``ttl - margin`` after the last renewal that Redis confirmed (measured from when that renewal
was *sent*), and never again after a renewal failed. A process that was paused (SIGSTOP, a
long GC, a swapped-out VM) wakes with ``valid()`` false and must stop measuring before doing
anything else, whatever Redis still says.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import redis.asyncio as aioredis

from app.fleet.client import DEFAULT_PREFIX

Clock = Callable[[], float]

# KEYS: lease, epoch counter. ARGV: holder, ttl ms, lowest epoch the caller has seen.
# The lease is set only if absent (SET NX PX); the counter moves on in the same step.
_ACQUIRE = """
local e = tonumber(redis.call('GET', KEYS[2]) or '0') + 1
local floor = tonumber(ARGV[3])
if e <= floor then e = floor + 1 end
if not redis.call('SET', KEYS[1], ARGV[1] .. '/' .. e, 'NX', 'PX', ARGV[2]) then
  return 0
end
redis.call('SET', KEYS[2], e)
return e
"""

# KEYS: lease, epoch counter. ARGV: token, ttl ms, epoch.
# 1: extended. 2: the key had vanished (Redis lost its data) and nobody acquired since, so the
# lease is written back (re-asserted) and the counter is restored. 0: lost.
_RENEW = """
local v = redis.call('GET', KEYS[1])
if v == ARGV[1] then
  redis.call('PEXPIRE', KEYS[1], ARGV[2])
  return 1
end
if v then return 0 end
local e = tonumber(redis.call('GET', KEYS[2]) or '0')
local mine = tonumber(ARGV[3])
if e > mine then return 0 end
redis.call('SET', KEYS[1], ARGV[1], 'PX', ARGV[2])
if e < mine then redis.call('SET', KEYS[2], mine) end
return 2
"""

# KEYS: lease. ARGV: token. Deletes only our own lease.
_RELEASE = """
if redis.call('GET', KEYS[1]) == ARGV[1] then
  return redis.call('DEL', KEYS[1])
end
return 0
"""


@dataclass
class Lease:
    """One camera held by this replica at one epoch."""

    camera: str
    holder: str
    epoch: int
    ttl_s: float
    margin_s: float
    renewed_at: float
    clock: Clock = field(default=time.monotonic, repr=False)
    failed: bool = False

    @property
    def token(self) -> str:
        """The value stored in Redis: holder and epoch."""
        return f"{self.holder}/{self.epoch}"

    @property
    def deadline(self) -> float:
        """The monotonic time after which this lease must not be used."""
        return self.renewed_at + self.ttl_s - self.margin_s

    def remaining_s(self) -> float:
        """Seconds of validity left (0 once invalid)."""
        if self.failed:
            return 0.0
        return max(0.0, self.deadline - self.clock())

    def valid(self) -> bool:
        """Whether the holder may go on measuring this camera right now."""
        return not self.failed and self.clock() < self.deadline

    def confirm(self, sent_at: float) -> None:
        """A renewal sent at ``sent_at`` (monotonic) was confirmed by Redis."""
        if not self.failed:
            self.renewed_at = max(self.renewed_at, sent_at)

    def fail(self) -> None:
        """A renewal was refused: the lease is gone for good."""
        self.failed = True


def parse_token(value: str | bytes | None) -> tuple[str, int] | None:
    """``(holder, epoch)`` from a lease key's value, None when absent or malformed."""
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    if not value:
        return None
    holder, sep, epoch = value.rpartition("/")
    if not sep or not holder or not epoch.isdigit():
        return None
    return holder, int(epoch)


class LeaseManager:
    """Acquire, renew and release camera leases for one holder (a replica id)."""

    def __init__(
        self,
        client: aioredis.Redis,
        holder: str,
        *,
        ttl_s: float,
        margin_s: float = 2.0,
        prefix: str = DEFAULT_PREFIX,
        clock: Clock = time.monotonic,
    ) -> None:
        if "/" in holder or not holder:
            raise ValueError(f"a lease holder id must be non-empty without '/', got {holder!r}")
        if ttl_s <= margin_s:
            raise ValueError(f"lease TTL {ttl_s} s must exceed the safety margin {margin_s} s")
        self.client = client
        self.holder = holder
        self.ttl_s = ttl_s
        self.margin_s = margin_s
        self.prefix = prefix
        self.clock = clock
        self._acquire = client.register_script(_ACQUIRE)
        self._renew = client.register_script(_RENEW)
        self._release = client.register_script(_RELEASE)

    @property
    def ttl_ms(self) -> int:
        return max(1, int(self.ttl_s * 1000))

    def lease_key(self, camera: str) -> str:
        return f"{self.prefix}:lease:{camera}"

    def epoch_key(self, camera: str) -> str:
        return f"{self.prefix}:epoch:{camera}"

    async def acquire(self, camera: str, *, min_epoch: int = 0) -> Lease | None:
        """The camera's lease at a new epoch, or None while another replica holds it.

        ``min_epoch``: the highest epoch this replica has seen for the camera; the new epoch is
        above it even when Redis lost its counter."""
        sent = self.clock()
        epoch = int(
            await self._acquire(
                keys=[self.lease_key(camera), self.epoch_key(camera)],
                args=[self.holder, self.ttl_ms, int(min_epoch)],
            )
        )
        if epoch <= 0:
            return None
        return Lease(camera, self.holder, epoch, self.ttl_s, self.margin_s, sent, self.clock)

    async def renew(self, lease: Lease) -> bool:
        """Extend ``lease``; False (and the lease failed for good) when it was lost or had
        already run past its deadline here. Raises the client's error while Redis is away,
        leaving the lease to run out on its own clock."""
        return (await self.renew_many([lease]))[lease.camera]

    async def renew_many(self, leases: Sequence[Lease]) -> dict[str, bool]:
        """Renew several leases in one round trip: camera → still held."""
        out: dict[str, bool] = {}
        live = []
        for lease in leases:
            if lease.valid():
                live.append(lease)
            else:
                lease.fail()
                out[lease.camera] = False
        if not live:
            return out
        sent = self.clock()
        async with self.client.pipeline(transaction=False) as pipe:
            for lease in live:
                await self._renew(
                    keys=[self.lease_key(lease.camera), self.epoch_key(lease.camera)],
                    args=[lease.token, self.ttl_ms, lease.epoch],
                    client=pipe,
                )
            replies = await pipe.execute()
        for lease, reply in zip(live, replies, strict=True):
            if int(reply) > 0 and lease.valid():
                lease.confirm(sent)
                out[lease.camera] = True
            else:
                lease.fail()
                out[lease.camera] = False
        return out

    async def release(self, lease: Lease) -> bool:
        """Give the camera up; True when this lease was still ours in Redis."""
        return (await self.release_many([lease]))[lease.camera]

    async def release_many(self, leases: Iterable[Lease]) -> dict[str, bool]:
        """Release several leases in one round trip; each is failed locally first, so nothing
        goes on measuring whatever Redis answers."""
        todo = list(leases)
        for lease in todo:
            lease.fail()
        if not todo:
            return {}
        async with self.client.pipeline(transaction=False) as pipe:
            for lease in todo:
                await self._release(
                    keys=[self.lease_key(lease.camera)], args=[lease.token], client=pipe
                )
            replies = await pipe.execute()
        return {lease.camera: int(r) > 0 for lease, r in zip(todo, replies, strict=True)}

    async def holders(self, cameras: Sequence[str]) -> dict[str, tuple[str, int] | None]:
        """Who holds each camera now, and at which epoch (None: free)."""
        if not cameras:
            return {}
        values = await self.client.mget([self.lease_key(c) for c in cameras])
        return {c: parse_token(v) for c, v in zip(cameras, values, strict=True)}

    async def epoch(self, camera: str) -> int:
        """The camera's latest epoch (0 before its first acquisition)."""
        value = await self.client.get(self.epoch_key(camera))
        return int(value) if value else 0

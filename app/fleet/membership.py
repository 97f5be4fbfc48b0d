"""The live replicas: a sorted set scored by each member's expiry on Redis's own clock.

A heartbeat refreshes the caller's expiry, drops members past theirs, and answers the live
set with how long each has been a member (its join age, which drives the placement hold-off).
Time comes from Redis's ``TIME`` inside the script, so replicas with skewed clocks agree.
"""

from __future__ import annotations

from dataclasses import dataclass

import redis.asyncio as aioredis

from app.fleet.client import DEFAULT_PREFIX

# KEYS: members (zset id → expiry ms), joined (hash id → first heartbeat ms).
# ARGV: id (empty: read only), ttl ms. Answers {now ms, ids, joined ms per id}.
_HEARTBEAT = """
local t = redis.call('TIME')
local now = tonumber(t[1]) * 1000 + math.floor(tonumber(t[2]) / 1000)
if ARGV[1] ~= '' then
  redis.call('ZADD', KEYS[1], now + tonumber(ARGV[2]), ARGV[1])
  redis.call('HSETNX', KEYS[2], ARGV[1], now)
end
local dead = redis.call('ZRANGEBYSCORE', KEYS[1], '-inf', now)
for i = 1, #dead do
  redis.call('ZREM', KEYS[1], dead[i])
  redis.call('HDEL', KEYS[2], dead[i])
end
local live = redis.call('ZRANGE', KEYS[1], 0, -1)
local joined = {}
for i = 1, #live do
  local j = redis.call('HGET', KEYS[2], live[i])
  if not j then
    redis.call('HSET', KEYS[2], live[i], now)
    j = now
  end
  joined[i] = tostring(j)
end
return {now, live, joined}
"""


@dataclass(frozen=True)
class View:
    """The live members at one instant: id → seconds since it joined."""

    now_ms: int
    ages_s: dict[str, float]

    @property
    def ids(self) -> list[str]:
        return sorted(self.ages_s)


class Membership:
    """This replica's heartbeat in the fleet's member set."""

    def __init__(
        self,
        client: aioredis.Redis,
        replica_id: str,
        *,
        ttl_s: float,
        prefix: str = DEFAULT_PREFIX,
    ) -> None:
        if not replica_id:
            raise ValueError("a replica id must not be empty")
        self.client = client
        self.replica_id = replica_id
        self.ttl_s = ttl_s
        self.members_key = f"{prefix}:replicas"
        self.joined_key = f"{prefix}:replicas:joined"
        self._script = client.register_script(_HEARTBEAT)

    async def _run(self, member: str) -> View:
        now, ids, joined = await self._script(
            keys=[self.members_key, self.joined_key],
            args=[member, max(1, int(self.ttl_s * 1000))],
        )
        now_ms = int(now)
        ages = {i: max(0.0, (now_ms - int(j)) / 1000) for i, j in zip(ids, joined, strict=True)}
        return View(now_ms, ages)

    async def heartbeat(self) -> View:
        """Refresh this replica's membership; the live set after it."""
        return await self._run(self.replica_id)

    async def view(self) -> View:
        """The live set, without a heartbeat of our own."""
        return await self._run("")

    async def leave(self) -> None:
        """Leave at once (SIGTERM), so the others plan without us at their next look."""
        async with self.client.pipeline(transaction=True) as pipe:
            pipe.zrem(self.members_key, self.replica_id)
            pipe.hdel(self.joined_key, self.replica_id)
            await pipe.execute()

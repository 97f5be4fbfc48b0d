"""Per-camera state every replica reads: the ended tracks (a capped list that survives a
camera's move to another replica) and the source status its owner last wrote (a hash with
an expiry, so a dead owner's status fades)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import orjson
import redis.asyncio as aioredis

from app.fleet.client import DEFAULT_PREFIX


class TrackHistory:
    """Ended tracks per camera, newest first, at most ``limit`` kept (``MOHE_TRACK_HISTORY``).

    A track is identified by camera + epoch + track id: trackers restart on a move, so the
    epoch tells two owners' track 1 apart."""

    def __init__(
        self, client: aioredis.Redis, *, limit: int = 200, prefix: str = DEFAULT_PREFIX
    ) -> None:
        if limit < 1:
            raise ValueError(f"the history limit must be at least 1, got {limit}")
        self.client = client
        self.limit = limit
        self.prefix = prefix

    def _key(self, camera: str) -> str:
        return f"{self.prefix}:tracks:{camera}"

    async def add(self, camera: str, track: Mapping[str, Any]) -> None:
        """Record one ended track."""
        async with self.client.pipeline(transaction=True) as pipe:
            pipe.lpush(self._key(camera), orjson.dumps(dict(track)))
            pipe.ltrim(self._key(camera), 0, self.limit - 1)
            await pipe.execute()

    async def list(self, camera: str, limit: int | None = None) -> list[dict[str, Any]]:
        """The camera's ended tracks, newest first."""
        n = self.limit if limit is None else max(0, min(limit, self.limit))
        if n == 0:
            return []
        raw = await self.client.lrange(self._key(camera), 0, n - 1)
        out = []
        for item in raw:
            data = orjson.loads(item)
            if isinstance(data, dict):
                out.append(data)
        return out

    async def forget(self, camera: str) -> None:
        """Drop the camera's history (its profile was deleted)."""
        await self.client.delete(self._key(camera))


class SourceStatus:
    """The source status each owner writes for its cameras, gone ``ttl_s`` after the last
    write, so ``GET /cameras`` on any replica shows the owner's view (or nothing)."""

    def __init__(
        self, client: aioredis.Redis, *, ttl_s: float = 10.0, prefix: str = DEFAULT_PREFIX
    ) -> None:
        self.client = client
        self.ttl_ms = max(1, int(ttl_s * 1000))
        self.prefix = prefix

    def _key(self, camera: str) -> str:
        return f"{self.prefix}:status:{camera}"

    async def write(
        self, camera: str, owner: str, epoch: int, status: Mapping[str, Any]
    ) -> None:
        """The owner's latest status for ``camera`` (values stored as JSON)."""
        fields = {k: orjson.dumps(v) for k, v in status.items()}
        fields["owner"] = orjson.dumps(owner)
        fields["epoch"] = orjson.dumps(epoch)
        async with self.client.pipeline(transaction=True) as pipe:
            pipe.delete(self._key(camera))
            pipe.hset(self._key(camera), mapping=fields)  # type: ignore[arg-type]
            pipe.pexpire(self._key(camera), self.ttl_ms)
            await pipe.execute()

    async def read_many(self, cameras: Sequence[str]) -> dict[str, dict[str, Any] | None]:
        """Each camera's last written status, None where none is current."""
        if not cameras:
            return {}
        async with self.client.pipeline(transaction=False) as pipe:
            for camera in cameras:
                pipe.hgetall(self._key(camera))
            replies = await pipe.execute()
        out: dict[str, dict[str, Any] | None] = {}
        for camera, fields in zip(cameras, replies, strict=True):
            out[camera] = {k: orjson.loads(v) for k, v in fields.items()} if fields else None
        return out

    async def read(self, camera: str) -> dict[str, Any] | None:
        return (await self.read_many([camera]))[camera]

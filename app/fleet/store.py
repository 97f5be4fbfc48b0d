"""Profiles in Redis: the fleet's one store, seen by every replica within a second or two.

- ``PREFIX:profiles``: hash, id → profile JSON text (validation stays with the caller);
- ``PREFIX:profiles:prev``: hash, id → the version before the latest change (as ``.bak``);
- ``PREFIX:profiles:rev``: the revision, incremented by every change;
- ``PREFIX:profiles:changes``: a capped stream of ``{op, id, revision}`` (op: put, delete,
  reload), which :class:`ProfileWatcher` follows with ``XREAD BLOCK``;
- ``PREFIX:profiles:seeded``: set once the store was first filled, so deleting every profile
  does not bring the seed folder back on the next start.

Each change is one Lua script: the profile, its previous version, the revision and the
stream entry move together or not at all.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import logging
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import redis.asyncio as aioredis

from app.core.files import write_text_atomic
from app.fleet.client import DEFAULT_PREFIX, REDIS_DOWN, reraise_if_cancelled, stream_entries

log = logging.getLogger("mohe.fleet")

ChangeOp = Literal["put", "delete", "reload"]

# KEYS: profiles, prev, rev, stream. ARGV: id, text, stream cap.
_PUT = """
local old = redis.call('HGET', KEYS[1], ARGV[1])
if old == ARGV[2] then return tonumber(redis.call('GET', KEYS[3]) or '0') end
if old then redis.call('HSET', KEYS[2], ARGV[1], old) end
redis.call('HSET', KEYS[1], ARGV[1], ARGV[2])
local rev = redis.call('INCR', KEYS[3])
redis.call('XADD', KEYS[4], 'MAXLEN', '~', ARGV[3], '*', 'op', 'put', 'id', ARGV[1],
           'revision', rev)
return rev
"""

# KEYS: profiles, prev, rev, stream. ARGV: id, stream cap. 0 when there was no such profile.
_DELETE = """
local old = redis.call('HGET', KEYS[1], ARGV[1])
if not old then return 0 end
redis.call('HSET', KEYS[2], ARGV[1], old)
redis.call('HDEL', KEYS[1], ARGV[1])
local rev = redis.call('INCR', KEYS[3])
redis.call('XADD', KEYS[4], 'MAXLEN', '~', ARGV[2], '*', 'op', 'delete', 'id', ARGV[1],
           'revision', rev)
return rev
"""

# KEYS: profiles, prev, rev, stream, seeded. ARGV: mode (replace|merge|seed), cap, id, text...
# seed: only into a store never filled before. replace: drop the ids not given.
_BULK = """
local mode = ARGV[1]
if mode == 'seed' then
  if redis.call('EXISTS', KEYS[5]) == 1 or redis.call('HLEN', KEYS[1]) > 0 then
    redis.call('SET', KEYS[5], '1')
    return -1
  end
end
local given = {}
local changed = 0
for i = 3, #ARGV, 2 do
  local id, text = ARGV[i], ARGV[i + 1]
  given[id] = true
  local old = redis.call('HGET', KEYS[1], id)
  if old ~= text then
    if old then redis.call('HSET', KEYS[2], id, old) end
    redis.call('HSET', KEYS[1], id, text)
    changed = changed + 1
  end
end
if mode == 'replace' then
  for _, id in ipairs(redis.call('HKEYS', KEYS[1])) do
    if not given[id] then
      redis.call('HSET', KEYS[2], id, redis.call('HGET', KEYS[1], id))
      redis.call('HDEL', KEYS[1], id)
      changed = changed + 1
    end
  end
end
redis.call('SET', KEYS[5], '1')
if changed == 0 then return tonumber(redis.call('GET', KEYS[3]) or '0') end
local rev = redis.call('INCR', KEYS[3])
redis.call('XADD', KEYS[4], 'MAXLEN', '~', ARGV[2], '*', 'op', 'reload', 'id', '',
           'revision', rev)
return rev
"""


@dataclass(frozen=True)
class Change:
    """One entry of the control stream; ``id`` is None for a reload (every profile)."""

    op: ChangeOp
    id: str | None
    revision: int


def _safe_file_id(profile_id: str) -> str:
    if (
        not profile_id
        or profile_id.startswith(".")
        or any(c in profile_id for c in "/\\\x00")
        or len(profile_id) > 200
    ):
        raise ValueError(f"profile id {profile_id!r} cannot be a file name")
    return profile_id


#: Reads a profile file and answers its id, raising ValueError to leave it out (the caller
#: validates). The default: the file's stem.
FileReader = Callable[[Path, str], str]


def _stem(path: Path, _text: str) -> str:
    return path.stem


class ProfileStore:
    """The profiles of every camera, shared by the fleet."""

    def __init__(
        self, client: aioredis.Redis, *, prefix: str = DEFAULT_PREFIX, stream_cap: int = 1000
    ) -> None:
        self.client = client
        self.stream_cap = stream_cap
        self.key = f"{prefix}:profiles"
        self.prev_key = f"{prefix}:profiles:prev"
        self.rev_key = f"{prefix}:profiles:rev"
        self.stream_key = f"{prefix}:profiles:changes"
        self.seeded_key = f"{prefix}:profiles:seeded"
        self._put = client.register_script(_PUT)
        self._delete = client.register_script(_DELETE)
        self._bulk = client.register_script(_BULK)

    @property
    def _keys(self) -> list[str]:
        return [self.key, self.prev_key, self.rev_key, self.stream_key, self.seeded_key]

    async def get(self, profile_id: str) -> str | None:
        value = await self.client.hget(self.key, profile_id)
        return None if value is None else str(value)

    async def previous(self, profile_id: str) -> str | None:
        """The version before the latest change (kept also after a delete)."""
        value = await self.client.hget(self.prev_key, profile_id)
        return None if value is None else str(value)

    async def all(self) -> dict[str, str]:
        return {str(k): str(v) for k, v in (await self.client.hgetall(self.key)).items()}

    async def ids(self) -> list[str]:
        return sorted(str(k) for k in await self.client.hkeys(self.key))

    async def revision(self) -> int:
        value = await self.client.get(self.rev_key)
        return int(value) if value else 0

    async def put(self, profile_id: str, text: str) -> int:
        """Store ``text`` as the profile; the revision after it (unchanged if the text is)."""
        if not profile_id:
            raise ValueError("a profile id must not be empty")
        return int(
            await self._put(keys=self._keys[:4], args=[profile_id, text, self.stream_cap])
        )

    async def delete(self, profile_id: str) -> int | None:
        """Remove the profile; the new revision, or None when there was none."""
        rev = int(await self._delete(keys=self._keys[:4], args=[profile_id, self.stream_cap]))
        return rev or None

    async def bulk(
        self, profiles: Mapping[str, str], mode: Literal["merge", "replace", "seed"]
    ) -> int:
        """Write many profiles in one change (one ``reload`` entry); -1 when ``seed`` found
        the store already filled once."""
        args: list[str | int] = [mode, self.stream_cap]
        for pid, text in sorted(profiles.items()):
            args += [pid, text]
        return int(await self._bulk(keys=self._keys, args=args))

    def read_dir(self, folder: Path, reader: FileReader = _stem) -> dict[str, str]:
        """Every ``*.json`` of ``folder`` the reader accepts: id → text."""
        out: dict[str, str] = {}
        for path in sorted(Path(folder).glob("*.json")):
            text = path.read_text(encoding="utf-8")
            try:
                out[reader(path, text)] = text
            except ValueError as exc:
                log.warning("fleet: profile %s left out: %s", path, exc)
        return out

    async def seed_from_dir(self, folder: Path, reader: FileReader = _stem) -> int:
        """Fill a store that was never filled from ``folder``; the profiles written (0 when
        the store had been filled before, by this replica or another)."""
        profiles = self.read_dir(folder, reader)
        if await self.bulk(profiles, "seed") < 0:
            return 0
        return len(profiles)

    async def export_dir(self, folder: Path) -> list[Path]:
        """Write every profile to ``folder/ID.json`` (each file replaced atomically)."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        written = []
        for pid, text in sorted((await self.all()).items()):
            path = folder / f"{_safe_file_id(pid)}.json"
            write_text_atomic(path, text if text.endswith("\n") else text + "\n")
            written.append(path)
        return written

    async def import_dir(
        self, folder: Path, *, replace: bool = False, reader: FileReader = _stem
    ) -> int:
        """Load ``folder``'s profiles in one change; with ``replace`` the profiles not in the
        folder are removed. The revision after it."""
        if not Path(folder).is_dir():
            raise FileNotFoundError(f"no such folder: {folder}")
        return await self.bulk(self.read_dir(folder, reader), "replace" if replace else "merge")


OnChange = Callable[[Change], Awaitable[None] | None]


class ProfileWatcher:
    """Follows the control stream and calls ``on_change`` for each change, from any replica.

    After Redis was away, or when entries were missed (the stream is capped), it reports one
    ``reload`` so the caller re-reads everything. The first look only sets the starting point:
    the caller reads the store itself when it starts."""

    def __init__(self, store: ProfileStore, on_change: OnChange, *, block_ms: int = 1000) -> None:
        self.store = store
        self.on_change = on_change
        self.block_ms = block_ms
        self.revision: int | None = None
        self._task: asyncio.Task[None] | None = None
        self._stopping = False

    def start(self) -> None:
        self._stopping = False
        self._task = asyncio.create_task(self.run())

    async def stop(self) -> None:
        self._stopping = True
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None

    async def _emit(self, change: Change) -> None:
        try:
            result = self.on_change(change)
            if inspect.isawaitable(result):
                await result
        except Exception:
            log.exception("profile change callback failed for %s", change)

    async def run(self) -> None:
        client = self.store.client
        last: str | None = None
        away = False
        while not self._stopping:
            try:
                if last is None:
                    tail = await client.xrevrange(self.store.stream_key, count=1)
                    last = str(tail[0][0]) if tail else "0-0"
                    rev = await self.store.revision()
                    # After an outage anything may have changed, the revision counter with
                    # it (a Redis that lost its data counts from 0 again): re-read it all.
                    if self.revision is not None and (away or rev != self.revision):
                        await self._emit(Change("reload", None, rev))
                    self.revision = rev
                    away = False
                reply = await client.xread(
                    {self.store.stream_key: last}, block=self.block_ms, count=500
                )
                for entry_id, fields in stream_entries(reply):
                        last = entry_id
                        rev = int(fields.get("revision", 0))
                        op = fields.get("op", "reload")
                        seen = self.revision or 0
                        if rev <= seen:
                            continue
                        if rev > seen + 1 or op not in ("put", "delete"):
                            change = Change("reload", None, rev)
                        else:
                            change = Change(op, fields.get("id") or None, rev)  # type: ignore[arg-type]
                        self.revision = rev
                        await self._emit(change)
            except REDIS_DOWN:
                reraise_if_cancelled()
                if self._stopping:
                    return
                last, away = None, True
                await asyncio.sleep(0.5)

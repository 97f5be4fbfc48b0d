"""Profiles in Redis: changes seen by a second client within 2 s, previous versions kept,
seeding an empty store once, export and import."""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

import pytest
from fleet_redis import RedisServer

from app.fleet.client import connect
from app.fleet.store import Change, ProfileStore, ProfileWatcher


def _profile(pid: str, height: float) -> str:
    return json.dumps({"id": pid, "camera_height_m": height})


def test_a_put_and_a_delete_reach_another_client_within_two_seconds(redis_url: str) -> None:
    async def scenario() -> None:
        writer = ProfileStore(connect(redis_url))
        reader = ProfileStore(connect(redis_url))
        seen: list[tuple[Change, float]] = []
        watcher = ProfileWatcher(reader, lambda ch: seen.append((ch, time.monotonic())))
        watcher.start()
        await asyncio.sleep(0.2)  # the watcher is blocked in XREAD
        t0 = time.monotonic()
        rev1 = await writer.put("cam1", _profile("cam1", 1.5))
        rev2 = await writer.put("cam1", _profile("cam1", 1.6))
        rev3 = await writer.delete("cam1")
        assert (rev1, rev2, rev3) == (1, 2, 3)
        while len(seen) < 3 and time.monotonic() - t0 < 2:
            await asyncio.sleep(0.01)
        assert [ch for ch, _ in seen] == [
            Change("put", "cam1", 1), Change("put", "cam1", 2), Change("delete", "cam1", 3),
        ]
        assert max(t for _, t in seen) - t0 < 2.0
        assert await reader.get("cam1") is None
        assert await reader.previous("cam1") == _profile("cam1", 1.6)
        assert await reader.revision() == 3
        assert await writer.delete("cam1") is None, "deleting a missing profile changes nothing"
        assert await writer.revision() == 3
        await watcher.stop()

    asyncio.run(scenario())


def test_the_previous_version_is_kept_and_an_unchanged_put_is_not_a_change(
    redis_url: str,
) -> None:
    async def scenario() -> None:
        store = ProfileStore(connect(redis_url))
        await store.put("a", _profile("a", 1.0))
        await store.put("a", _profile("a", 2.0))
        assert await store.previous("a") == _profile("a", 1.0)
        assert await store.put("a", _profile("a", 2.0)) == 2
        assert await store.all() == {"a": _profile("a", 2.0)}
        assert await store.client.xlen(store.stream_key) == 2

    asyncio.run(scenario())


def test_an_empty_store_is_seeded_once_from_a_folder(redis_url: str, tmp_path: Path) -> None:
    (tmp_path / "lobby.json").write_text(_profile("lobby", 3.0))
    (tmp_path / "gate.json").write_text(_profile("gate", 4.0))
    (tmp_path / "broken.json").write_text("{not json")
    (tmp_path / "notes.txt").write_text("ignored")

    def reader(path: Path, text: str) -> str:
        try:
            json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(str(exc)) from exc
        return path.stem

    async def scenario() -> None:
        a = ProfileStore(connect(redis_url))
        b = ProfileStore(connect(redis_url))
        counts = await asyncio.gather(
            a.seed_from_dir(tmp_path, reader), b.seed_from_dir(tmp_path, reader)
        )
        assert sorted(counts) == [0, 2], "two replicas starting together seed once"
        assert await a.ids() == ["gate", "lobby"]
        await a.delete("gate")
        await a.delete("lobby")
        assert await b.seed_from_dir(tmp_path, reader) == 0, "an emptied store is not re-seeded"
        assert await b.ids() == []

    asyncio.run(scenario())


def test_export_then_import_restores_the_store(redis_url: str, tmp_path: Path) -> None:
    async def scenario() -> None:
        store = ProfileStore(connect(redis_url))
        await store.put("lobby", _profile("lobby", 3.0))
        await store.put("gate", _profile("gate", 4.0))
        written = await store.export_dir(tmp_path / "backup")
        assert sorted(p.name for p in written) == ["gate.json", "lobby.json"]
        assert json.loads((tmp_path / "backup" / "gate.json").read_text())["id"] == "gate"
        await store.client.flushall()
        rev = await store.import_dir(tmp_path / "backup")
        assert rev == 1 and await store.all() == {
            "gate": _profile("gate", 4.0) + "\n", "lobby": _profile("lobby", 3.0) + "\n",
        }
        await store.put("extra", _profile("extra", 1.0))
        await store.import_dir(tmp_path / "backup", replace=True)
        assert await store.ids() == ["gate", "lobby"]
        with pytest.raises(FileNotFoundError, match="no such folder"):
            await store.import_dir(tmp_path / "missing")
        await store.put("../evil", "{}")
        with pytest.raises(ValueError, match="cannot be a file name"):
            await store.export_dir(tmp_path / "again")

    asyncio.run(scenario())


def test_a_watcher_reloads_after_redis_comes_back(own_redis: RedisServer) -> None:
    async def scenario() -> None:
        store = ProfileStore(connect(own_redis.url, timeout_s=0.5))
        await store.put("a", _profile("a", 1.0))
        seen: list[Change] = []
        watcher = ProfileWatcher(store, seen.append, block_ms=200)
        watcher.start()
        await asyncio.sleep(0.3)
        own_redis.stop()
        await asyncio.sleep(0.5)
        own_redis.start()
        other = ProfileStore(connect(own_redis.url))
        # The restarted Redis lost everything, and its revision counts from 0 to 1 again.
        assert await other.put("b", _profile("b", 2.0)) == 1
        t0 = time.monotonic()
        while not seen and time.monotonic() - t0 < 3:
            await asyncio.sleep(0.02)
        assert seen and seen[0].op == "reload"
        await watcher.stop()

    asyncio.run(scenario())

"""A fleet node built from the settings, on a real Redis."""

from __future__ import annotations

import asyncio

import pytest

from app.core.config import Settings
from app.fleet.node import FleetNode


def test_a_node_from_the_settings_owns_the_cameras_and_gives_them_back_on_stop(
    redis_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MOHE_REDIS_URL", redis_url)
    monkeypatch.setenv("MOHE_LEASE_TTL_S", "3")
    monkeypatch.setenv("MOHE_MAX_CAMERAS", "2")
    monkeypatch.setenv("MOHE_REPLICA_ID", "node-1")
    settings = Settings()
    running: dict[str, int] = {}

    def on_acquire(cam: str, epoch: int) -> None:
        running[cam] = epoch

    def on_lose(cam: str, epoch: int, why: str) -> None:
        assert running.pop(cam) == epoch

    async def scenario() -> None:
        node = FleetNode.from_settings(
            settings, lambda: ["a", "b", "c"], on_acquire, on_lose
        )
        assert node.replica_id == "node-1" and not node.ready()
        await node.start()
        for _ in range(100):
            if len(running) == 2:
                break
            await asyncio.sleep(0.02)
        assert len(running) == 2, "MOHE_MAX_CAMERAS caps what one replica owns"
        assert node.ready() and node.metrics.owned == 2
        await node.stop()
        assert running == {}

    asyncio.run(scenario())


def test_a_node_needs_a_redis_url(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("MOHE_REDIS_URL", raising=False)
    with pytest.raises(ValueError, match="MOHE_REDIS_URL"):
        FleetNode.from_settings(Settings(), list, lambda c, e: None, lambda c, e, w: None)

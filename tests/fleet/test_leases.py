"""Camera leases on a real Redis: one holder, fenced epochs, a local deadline."""

from __future__ import annotations

import asyncio
import time

import pytest
from support import ManualClock

from app.fleet.client import connect
from app.fleet.leases import LeaseManager


def test_one_holder_at_a_time_and_epochs_increase(redis_url: str) -> None:
    async def scenario() -> None:
        client = connect(redis_url)
        a = LeaseManager(client, "rep-a", ttl_s=5)
        b = LeaseManager(client, "rep-b", ttl_s=5)
        la = await a.acquire("cam1")
        assert la is not None and la.epoch == 1
        assert await b.acquire("cam1") is None
        assert await a.acquire("cam1") is None, "a second acquire by the holder must not re-enter"
        assert (await b.holders(["cam1", "cam2"])) == {"cam1": ("rep-a", 1), "cam2": None}
        assert await a.release(la)
        lb = await b.acquire("cam1")
        assert lb is not None and lb.epoch == 2
        assert await b.epoch("cam1") == 2
        await client.aclose()

    asyncio.run(scenario())


def test_a_stale_holder_cannot_renew_or_release_after_another_acquired(redis_url: str) -> None:
    async def scenario() -> None:
        client = connect(redis_url)
        a = LeaseManager(client, "rep-a", ttl_s=0.4, margin_s=0.1)
        b = LeaseManager(client, "rep-b", ttl_s=5)
        la = await a.acquire("cam1")
        assert la is not None
        await asyncio.sleep(0.5)  # a is "paused" past its TTL; Redis expires the key
        lb = await b.acquire("cam1")
        assert lb is not None and lb.epoch == la.epoch + 1
        la.renewed_at = time.monotonic()  # even a holder whose own clock is fooled...
        assert not await a.renew(la)  # ...is fenced by Redis: the token names an old epoch
        assert not await a.release(la)
        assert not la.valid()
        assert await b.holders(["cam1"]) == {"cam1": ("rep-b", lb.epoch)}
        assert await b.renew(lb)
        await client.aclose()

    asyncio.run(scenario())


def test_a_paused_holder_is_invalid_at_ttl_minus_margin_on_its_own_clock(redis_url: str) -> None:
    async def scenario() -> None:
        client = connect(redis_url)
        clock = ManualClock(1000.0)
        a = LeaseManager(client, "rep-a", ttl_s=10, margin_s=2, clock=clock)
        lease = await a.acquire("cam1")
        assert lease is not None
        clock.now += 7.99
        assert lease.valid() and lease.remaining_s() == pytest.approx(0.01)
        clock.now += 0.01  # TTL - 2 s after the acquisition was sent
        assert not lease.valid()
        # Redis still names us, but a holder past its deadline does not renew: it must stop.
        assert await a.holders(["cam1"]) == {"cam1": ("rep-a", 1)}
        assert not await a.renew(lease)
        clock.now -= 5  # and a clock that seems to come back changes nothing
        assert not lease.valid()
        await client.aclose()

    asyncio.run(scenario())


def test_a_renewal_moves_the_deadline_from_when_it_was_sent(redis_url: str) -> None:
    async def scenario() -> None:
        client = connect(redis_url)
        clock = ManualClock(1000.0)
        a = LeaseManager(client, "rep-a", ttl_s=10, margin_s=2, clock=clock)
        lease = await a.acquire("cam1")
        assert lease is not None
        clock.now += 5
        assert await a.renew(lease)
        assert lease.deadline == pytest.approx(clock.now + 8)
        ttl_ms = await client.pttl(a.lease_key("cam1"))
        assert 9000 < ttl_ms <= 10000
        await client.aclose()

    asyncio.run(scenario())


def test_a_valid_lease_is_reasserted_when_redis_lost_its_data(redis_url: str) -> None:
    async def scenario() -> None:
        client = connect(redis_url)
        a = LeaseManager(client, "rep-a", ttl_s=5)
        b = LeaseManager(client, "rep-b", ttl_s=5)
        first = await a.acquire("cam1")
        assert first is not None
        await a.release(first)
        lease = await a.acquire("cam1")
        assert lease is not None and lease.epoch == 2
        await client.flushall()  # a Redis restarted without persistence
        assert await a.renew(lease)
        assert await b.holders(["cam1"]) == {"cam1": ("rep-a", 2)}
        assert await b.epoch("cam1") == 2, "the epoch counter is restored with the lease"
        # A replica that acquired first after the loss wins; the old holder is refused.
        await client.flushall()
        other = await b.acquire("cam1", min_epoch=2)
        assert other is not None and other.epoch == 3, "epochs stay above what was seen"
        assert not await a.renew(lease)
        await client.aclose()

    asyncio.run(scenario())


def test_a_holder_id_with_a_slash_or_a_ttl_under_the_margin_is_refused(redis_url: str) -> None:
    client = connect(redis_url)
    with pytest.raises(ValueError, match="without '/'"):
        LeaseManager(client, "a/b", ttl_s=10)
    with pytest.raises(ValueError, match="must exceed"):
        LeaseManager(client, "a", ttl_s=2, margin_s=2)

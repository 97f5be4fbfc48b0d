"""Tickets, events, track history and source status shared through a real Redis."""

from __future__ import annotations

import asyncio
import time

from app.fleet.client import connect
from app.fleet.events import EventPublisher, EventReader, FleetEvent
from app.fleet.history import SourceStatus, TrackHistory
from app.fleet.tickets import TicketBook


def test_a_ticket_from_one_replica_is_redeemed_once_on_another(redis_url: str) -> None:
    async def scenario() -> None:
        a, b = TicketBook(connect(redis_url)), TicketBook(connect(redis_url))
        token = await a.issue("/stream")
        first, second = await asyncio.gather(b.redeem(token, "/stream"), a.redeem(token, "/stream"))
        assert sorted([first, second]) == [False, True], "a ticket must be accepted exactly once"
        assert not await b.redeem(token, "/stream")
        wrong = await a.issue("/stream")
        assert not await b.redeem(wrong, "/events"), "a ticket is tied to its route"
        assert not await b.redeem(wrong, "/stream"), "and spent by the wrong try"
        assert not await b.redeem("bad token with spaces", "/stream")
        short = TicketBook(connect(redis_url), ttl_s=0.2)
        late = await short.issue("/stream")
        await asyncio.sleep(0.3)
        assert not await b.redeem(late, "/stream"), "an expired ticket is refused"

    asyncio.run(scenario())


def test_one_reader_sees_the_events_of_two_publishers_with_owner_and_epoch(
    redis_url: str,
) -> None:
    async def scenario() -> None:
        pa = EventPublisher(connect(redis_url), "rep-a", cap=50)
        pb = EventPublisher(connect(redis_url), "rep-b", cap=50)
        await pa.publish({"type": "frame", "camera": "old"}, epoch=1)  # before the reader
        reader = EventReader(connect(redis_url), block_ms=200)
        got: list[FleetEvent] = []

        async def read() -> None:
            async for event in reader:
                got.append(event)
                if len(got) == 4:
                    return

        task = asyncio.create_task(read())
        await asyncio.sleep(0.1)
        await pa.publish({"type": "frame", "camera": "cam1"}, epoch=3)
        await pb.publish({"type": "frame", "camera": "cam2"}, epoch=7)
        await pb.publish_many([({"type": "track", "camera": "cam2", "track_id": 1}, 7),
                               ({"type": "handover", "camera": "cam3"}, 2)])
        await asyncio.wait_for(task, 3)
        assert [(e.data["camera"], e.data["owner"], e.data["epoch"]) for e in got] == [
            ("cam1", "rep-a", 3), ("cam2", "rep-b", 7), ("cam2", "rep-b", 7),
            ("cam3", "rep-b", 2),
        ]
        # A reader resuming from an id gets what came after it.
        again = EventReader(connect(redis_url), since=got[1].id, block_ms=200)
        it = aiter(again)
        assert (await anext(it)).id == got[2].id
        # The stream stays capped (approximately: whole nodes are trimmed).
        await pa.publish_many([({"type": "frame", "n": i}, 1) for i in range(500)])
        assert await pa.client.xlen(pa.key) < 250

    asyncio.run(scenario())


def test_track_history_survives_a_move_and_is_capped(redis_url: str) -> None:
    async def scenario() -> None:
        old_owner = TrackHistory(connect(redis_url), limit=3)
        for i in range(5):
            await old_owner.add("cam1", {"camera": "cam1", "epoch": 1, "track_id": i})
        new_owner = TrackHistory(connect(redis_url), limit=3)  # another replica after a move
        await new_owner.add("cam1", {"camera": "cam1", "epoch": 2, "track_id": 1})
        tracks = await new_owner.list("cam1")
        assert [(t["epoch"], t["track_id"]) for t in tracks] == [(2, 1), (1, 4), (1, 3)]
        assert await new_owner.list("cam1", limit=1) == tracks[:1]
        await new_owner.forget("cam1")
        assert await old_owner.list("cam1") == []

    asyncio.run(scenario())


def test_the_owner_status_is_read_anywhere_and_fades_when_not_rewritten(redis_url: str) -> None:
    async def scenario() -> None:
        owner = SourceStatus(connect(redis_url), ttl_s=0.3)
        other = SourceStatus(connect(redis_url))
        await owner.write("cam1", "rep-a", 4, {"state": "running", "fps": 2.5})
        assert await other.read("cam1") == {
            "state": "running", "fps": 2.5, "owner": "rep-a", "epoch": 4,
        }
        t0 = time.monotonic()
        while await other.read("cam1") is not None:
            assert time.monotonic() - t0 < 2
            await asyncio.sleep(0.05)
        assert await other.read_many(["cam1", "cam2"]) == {"cam1": None, "cam2": None}

    asyncio.run(scenario())

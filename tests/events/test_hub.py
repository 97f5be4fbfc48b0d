"""The event hub: bounded per-consumer queues, drops counted, camera filter, any thread."""

from __future__ import annotations

import asyncio
import threading

import pytest

from app.events.hub import EventHub


def test_a_slow_consumer_loses_old_events_not_memory() -> None:
    async def scenario() -> None:
        hub = EventHub(queue_size=4)
        hub.bind(asyncio.get_running_loop())
        slow, fast = hub.subscribe(), hub.subscribe()
        got_fast = []
        for seq in range(10):
            hub.publish({"type": "frame", "camera": "a", "seq": seq})
            event = await fast.get()
            assert event is not None
            got_fast.append(event["seq"])
        assert got_fast == list(range(10))  # not held back by the slow one
        assert slow.dropped == 6 and hub.dropped_total == 6
        kept = [(await slow.get() or {})["seq"] for _ in range(4)]
        assert kept == [6, 7, 8, 9]  # the newest four

    asyncio.run(scenario())


def test_camera_filter_and_publishing_from_other_threads() -> None:
    async def scenario() -> list[int]:
        hub = EventHub()
        hub.bind(asyncio.get_running_loop())
        only_b = hub.subscribe("b")
        threads = [threading.Thread(target=hub.publish, args=({"camera": c, "seq": i},))
                   for i, c in enumerate("abab")]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        seqs = []
        for _ in range(2):
            event = await asyncio.wait_for(only_b.get(), 5)
            assert event is not None and event["camera"] == "b"
            seqs.append(event["seq"])
        hub.close()
        assert await only_b.get() is None
        return sorted(seqs)

    assert asyncio.run(scenario()) == [1, 3]


def test_a_failing_sink_does_not_stop_the_others() -> None:
    hub = EventHub()
    seen: list[int] = []

    def broken(event: dict[str, object]) -> None:
        raise RuntimeError("sink down")

    hub.add_sink(broken)
    hub.add_sink(lambda e: seen.append(int(str(e["seq"]))))
    hub.publish({"seq": 1})
    assert seen == [1]


def test_queue_size_must_be_positive() -> None:
    with pytest.raises(ValueError, match="queue_size"):
        EventHub(queue_size=0)

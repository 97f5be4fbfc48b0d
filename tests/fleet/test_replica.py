"""Replicas sharing cameras through a real Redis: never two holders, quick handover on
release, and leases re-asserted after a Redis restart."""

from __future__ import annotations

import asyncio
import time
from collections import Counter
from collections.abc import Callable

from fleet_redis import RedisServer
from prometheus_client import CollectorRegistry, generate_latest
from support import ManualClock

from app.fleet.client import connect
from app.fleet.leases import LeaseManager
from app.fleet.metrics import FleetMetrics
from app.fleet.placement import Rules
from app.fleet.replica import LoseReason, Replica

CAMERAS = [f"cam{i}" for i in range(8)]
TTL_S = 3.0
MARGIN_S = 1.0


class Cameras:
    """What the replicas run, as their callbacks report it; fails a test on any overlap."""

    def __init__(self) -> None:
        self.running: dict[str, tuple[str, int]] = {}
        self.overlaps: list[str] = []
        self.epochs: dict[str, list[int]] = {}
        self.lost: list[tuple[str, str, LoseReason]] = []

    def hooks(self, rid: str) -> tuple[Callable[[str, int], None], Callable[..., None]]:
        def on_acquire(cam: str, epoch: int) -> None:
            if cam in self.running:
                self.overlaps.append(f"{cam}: {rid}@{epoch} while {self.running[cam]}")
            self.running[cam] = (rid, epoch)
            seen = self.epochs.setdefault(cam, [])
            if seen and epoch <= seen[-1]:
                self.overlaps.append(f"{cam}: epoch {epoch} after {seen[-1]}")
            seen.append(epoch)

        def on_lose(cam: str, epoch: int, why: LoseReason) -> None:
            assert self.running.get(cam) == (rid, epoch), (cam, rid, epoch, self.running)
            del self.running[cam]
            self.lost.append((rid, cam, why))

        return on_acquire, on_lose

    def per_replica(self) -> Counter[str]:
        return Counter(rid for rid, _ in self.running.values())


def _replica(
    url: str, rid: str, cams: Cameras, *, ttl_s: float = TTL_S, **kw: object
) -> Replica:
    on_acquire, on_lose = cams.hooks(rid)
    rules = kw.pop("rules", Rules(hold_off_s=0.5, max_moves=2))
    return Replica(
        connect(url, timeout_s=0.5), rid, lambda: CAMERAS, on_acquire, on_lose,
        ttl_s=ttl_s, margin_s=MARGIN_S, rules=rules, **kw,  # type: ignore[arg-type]
    )


async def _until(cond: Callable[[], bool], timeout_s: float, step_s: float = 0.02) -> float:
    """Seconds until ``cond()`` held; raises after ``timeout_s``."""
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"not within {timeout_s} s")
        await asyncio.sleep(step_s)
    return time.monotonic() - t0


def test_two_replicas_share_the_cameras_and_never_hold_one_at_once(redis_url: str) -> None:
    async def scenario() -> None:
        cams = Cameras()
        a, b = _replica(redis_url, "rep-a", cams), _replica(redis_url, "rep-b", cams)
        await a.start()
        await _until(lambda: len(cams.running) == len(CAMERAS), 3)
        assert cams.per_replica() == {"rep-a": 8}
        await b.start()  # joins, waits out its hold-off, then takes its half, two at a time
        await _until(lambda: cams.per_replica() == {"rep-a": 4, "rep-b": 4}, 8)
        # Balanced: nothing moves any more.
        moves = len(cams.lost)
        await asyncio.sleep(2.5)
        assert len(cams.lost) == moves
        assert cams.overlaps == []
        assert set(a.owned()) | set(b.owned()) == set(CAMERAS)
        assert not set(a.owned()) & set(b.owned())
        assert a.metrics.events["acquired"] == 8 and a.metrics.events["released"] == 4
        assert a.metrics.events["renewed"] > 0 and a.metrics.redis_up
        holders = await LeaseManager(a.client, "probe", ttl_s=5).holders(CAMERAS)
        assert {c: h[0] for c, h in holders.items() if h} == {
            c: r for c, (r, _) in cams.running.items()
        }
        await a.stop()
        await b.stop()

    asyncio.run(scenario())


def test_release_all_hands_the_cameras_over_within_a_second(redis_url: str) -> None:
    async def scenario() -> None:
        cams = Cameras()
        a, b = _replica(redis_url, "rep-a", cams), _replica(redis_url, "rep-b", cams)
        await a.start()
        await b.start()
        await _until(lambda: cams.per_replica() == {"rep-a": 4, "rep-b": 4}, 8)
        await a.stop()  # SIGTERM: stop the cameras, free the leases, leave, wake rep-b
        assert a.owned() == {}
        took = await _until(lambda: cams.per_replica() == {"rep-b": 8}, 3)
        assert took < 1.0, f"handover took {took:.2f} s"
        assert cams.overlaps == []
        assert {why for rid, _, why in cams.lost if rid == "rep-a"} >= {"released"}
        await b.stop()

    asyncio.run(scenario())


def test_a_killed_replica_cameras_move_after_its_leases_lapse(redis_url: str) -> None:
    async def scenario() -> None:
        cams = Cameras()
        a, b = _replica(redis_url, "rep-a", cams), _replica(redis_url, "rep-b", cams)
        await a.start()
        await b.start()
        await _until(lambda: cams.per_replica() == {"rep-a": 4, "rep-b": 4}, 8)
        theirs = {c for c, (r, _) in cams.running.items() if r == "rep-a"}
        await a.stop(release=False)  # like kill -9: nothing released
        for cam in theirs:  # what rep-a's process would have done: nothing, it is gone
            del cams.running[cam]
        took = await _until(lambda: cams.per_replica() == {"rep-b": 8}, TTL_S + 3)
        # the last renewal lapses (TTL), then rep-b's next round takes them (one tick)
        assert took <= TTL_S + b.tick_s + 1.0, f"took {took:.2f} s"
        assert cams.overlaps == []
        await b.stop()

    asyncio.run(scenario())


def test_leases_are_reasserted_within_ttl_after_a_redis_restart(own_redis: RedisServer) -> None:
    # A longer TTL than the other tests: the outage (a kill, then a restart that a loaded
    # machine may make slow) must stay within the leases' local validity for the cameras to
    # keep running, which is the property here.
    ttl_s = 6.0
    valid_s = ttl_s - MARGIN_S  # a lease's local validity after its last renewal
    tick_s = valid_s / 3  # a round's period
    # The last renewal came at most a round before the outage, and the first round after it
    # may still fail on the dead connection: the next one, a round later, re-asserts.
    keeps_running_s = valid_s - 2 * tick_s

    async def scenario() -> None:
        cams = Cameras()
        a = _replica(own_redis.url, "rep-a", cams, ttl_s=ttl_s)
        b = _replica(own_redis.url, "rep-b", cams, ttl_s=ttl_s)
        await a.start()
        await b.start()
        await _until(lambda: cams.per_replica() == {"rep-a": 4, "rep-b": 4}, 30)
        before = dict(cams.running)
        down = time.monotonic()
        own_redis.stop()  # every key is gone: no persistence
        own_redis.start()
        outage_s = time.monotonic() - down
        probe = LeaseManager(connect(own_redis.url), "probe", ttl_s=5)

        async def all_held() -> bool:
            holders = await probe.holders(CAMERAS)
            return all(holders.values())

        t0 = time.monotonic()
        while not await all_held():
            assert time.monotonic() - t0 < ttl_s + 1, "leases not re-asserted within TTL + 1 s"
            await asyncio.sleep(0.05)
        assert cams.overlaps == []
        if outage_s < keeps_running_s:
            # The cameras never stopped: the same owners at the same epochs.
            assert cams.running == before, f"stopped during an outage of {outage_s:.2f} s"
        else:  # an outage longer than the leases: they lapsed, and nothing else happened
            assert {why for _, _, why in cams.lost} <= {"expired", "lost"}
        await _until(lambda: a.redis_up and b.redis_up, ttl_s)
        await a.stop()
        await b.stop()

    asyncio.run(scenario())


def test_without_redis_a_replica_keeps_only_valid_leases_then_takes_cameras_back(
    own_redis: RedisServer,
) -> None:
    async def scenario() -> None:
        cams = Cameras()
        metrics = FleetMetrics("rep-a")
        a = _replica(own_redis.url, "rep-a", cams, metrics=metrics)
        await a.start()
        await _until(lambda: len(cams.running) == 8, 3)
        own_redis.stop()
        t0 = time.monotonic()
        await _until(lambda: not cams.running, TTL_S)
        # stopped at the local deadline (TTL - margin after the last renewal), not later
        assert time.monotonic() - t0 <= TTL_S - MARGIN_S + 0.5
        assert {why for _, _, why in cams.lost} == {"expired"}
        assert not a.may_measure("cam0") and a.owned() == {}
        assert not metrics.redis_up and metrics.owned == 0
        assert metrics.events["lost"] == 8
        await asyncio.sleep(0.5)
        assert not cams.running, "a replica without Redis must acquire nothing"
        own_redis.start()
        await _until(lambda: len(cams.running) == 8, TTL_S)
        assert metrics.redis_up and cams.overlaps == []
        await a.stop()

    asyncio.run(scenario())


def test_lease_metrics_are_exported_in_the_registry_given(redis_url: str) -> None:
    async def scenario() -> str:
        cams = Cameras()
        registry = CollectorRegistry()
        a = _replica(redis_url, "rep-a", cams, metrics=FleetMetrics("rep-a", registry))
        await a.start()
        await _until(lambda: len(cams.running) == 8, 3)
        await asyncio.sleep(a.tick_s * 1.5)
        await a.stop()
        return generate_latest(registry).decode()

    text = asyncio.run(scenario())
    assert 'mohe_lease_events_total{event="acquired"} 8.0' in text
    assert 'mohe_lease_events_total{event="released"} 8.0' in text
    assert 'mohe_owned_cameras{replica="rep-a"} 0.0' in text  # after release_all
    assert "mohe_redis_up 1.0" in text
    renewed = [
        ln for ln in text.splitlines()
        if ln.startswith('mohe_lease_events_total{event="renewed"}')
    ]
    assert renewed and float(renewed[0].split()[-1]) >= 1


def test_a_paused_replica_stops_its_cameras_then_retakes_them_at_a_new_epoch(
    redis_url: str,
) -> None:
    async def scenario() -> None:
        cams = Cameras()
        clock = ManualClock()
        a = _replica(redis_url, "rep-a", cams, clock=clock)
        await a.step()  # rounds driven by hand: no loop, no watchdog
        assert len(cams.running) == 8 and set(a.owned().values()) == {1}
        clock.now += TTL_S - MARGIN_S  # the process was paused until its leases' deadline
        assert not a.may_measure("cam0")
        await a.step()
        assert {why for _, _, why in cams.lost} == {"expired"}
        # Redis still named rep-a at epoch 1; the round freed those and took new leases.
        assert len(cams.running) == 8 and set(a.owned().values()) == {2}
        assert cams.overlaps == []

    asyncio.run(scenario())


def test_a_rolling_restart_of_three_replicas_keeps_every_camera_owned(redis_url: str) -> None:
    async def scenario() -> None:
        cams = Cameras()
        down_at: dict[str, float] = {}
        gaps: list[float] = []

        def tracked(rid: str) -> Replica:
            replica = _replica(redis_url, rid, cams)
            acquire, lose = replica.on_acquire, replica.on_lose

            def on_acquire(cam: str, epoch: int) -> None:
                acquire(cam, epoch)
                if cam in down_at:
                    gaps.append(time.monotonic() - down_at.pop(cam))

            def on_lose(cam: str, epoch: int, why: LoseReason) -> None:
                lose(cam, epoch, why)
                down_at[cam] = time.monotonic()

            replica.on_acquire, replica.on_lose = on_acquire, on_lose
            return replica

        fleet = [tracked(f"rep-{i}") for i in range(3)]
        for replica in fleet:
            await replica.start()
        await _until(lambda: sorted(cams.per_replica().values()) == [2, 3, 3], 10)
        for i in range(3):  # SIGTERM one, start its successor under a new id, wait for balance
            await fleet[i].stop()
            fleet[i] = tracked(f"rep-{i}-new")
            await fleet[i].start()
            await _until(lambda: len(cams.running) == len(CAMERAS), 2)
            await _until(lambda: sorted(cams.per_replica().values()) == [2, 3, 3], 10)
        assert set(cams.per_replica()) == {"rep-0-new", "rep-1-new", "rep-2-new"}
        assert cams.overlaps == []
        assert gaps and max(gaps) < 1.5, f"a camera went unmeasured for {max(gaps):.2f} s"
        for replica in fleet:
            await replica.stop()

    asyncio.run(scenario())


def test_a_redis_that_lost_its_keys_never_hands_a_held_camera_to_a_second_replica(
    redis_url: str,
) -> None:
    """Redis comes back empty (a restart without persistence). The replica whose round runs
    first sees every camera free and itself alone; it must not take the cameras its peer
    still holds on its own clock before that peer's next round re-asserts them."""

    async def scenario() -> None:
        cams = Cameras()
        a = _replica(redis_url, "rep-a", cams, rules=Rules(hold_off_s=0.0))
        b = _replica(redis_url, "rep-b", cams, rules=Rules(hold_off_s=0.0))
        for _ in range(4):  # rounds by hand, no background loops: the order is the test's
            await a.step()
            await b.step()
        assert cams.per_replica() == {"rep-a": 4, "rep-b": 4}
        before = dict(cams.running)
        await connect(redis_url).flushall()  # every key gone, as after the restart
        await b.step()  # b first: a's leases are valid on a's clock, unknown to Redis
        assert cams.overlaps == []
        # A replica started meanwhile takes none of them either: the generation says reset.
        c = _replica(redis_url, "rep-c", cams, rules=Rules(hold_off_s=0.0))
        await c.step()
        assert cams.overlaps == [] and c.owned() == {}
        await c.stop()
        await a.step()  # a re-asserts what it holds
        await b.step()
        assert cams.overlaps == [] and cams.running == before
        await a.stop()
        await b.stop()

    asyncio.run(scenario())

"""A real fleet on loopback: one ``redis-server``, three ``python -m app serve`` replicas
and nginx in front. The cameras pull a looping clip at 1 fps. The lease TTL is 5 s: a
holder stops 2 s before its lease lapses, and at 3 s a loaded machine that stalls a replica
for a second lets its leases lapse and be retaken over and over.

Skips, saying so, when redis-server or nginx is not installed.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
from fleet_cluster import (
    IDS,
    SCENE,
    Fleet,
    all_measured,
    cameras,
    collect,
    epochs_in_order,
    events_socket,
    nginx_binary,
    profile_text,
    running,
    settled,
    until,
    walker,
)
from scenes import encode

TTL_S = 5
CAMERAS = [f"cam{i}" for i in range(1, 6)]
#: The two real fleets (test_replicas, test_replicas_failover) run one after the other, on
#: one pytest-xdist worker: six replicas at once would only fight over the cores.
pytestmark = pytest.mark.xdist_group("real-fleet")


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Fleet]:
    nginx_binary()  # skips, saying so, without nginx
    fleet = Fleet(tmp_path_factory.mktemp("fleet"), ttl_s=TTL_S, cameras=CAMERAS)
    try:
        fleet.start_all()
        fleet.start_nginx()
        yield fleet
    finally:
        fleet.stop()


def test_every_camera_is_pulled_by_exactly_one_replica(fleet: Fleet) -> None:
    owners = settled(fleet, "r1", CAMERAS)
    assert set(owners.values()) <= set(IDS)
    for rid in IDS:  # every replica shows the same owners, and the owner's source status
        assert {c: e["owner"] for c, e in cameras(fleet, rid).items() if c in CAMERAS} == owners
    deadline = time.monotonic() + 4
    while time.monotonic() < deadline:
        pulled = {rid: running(fleet, rid) for rid in IDS}
        for a in IDS:
            for b in IDS:
                if a < b:
                    assert not pulled[a] & pulled[b], f"pulled twice: {pulled}"
        assert set().union(*pulled.values()) == set(CAMERAS)
        time.sleep(0.2)
    responses = [httpx.get(f"{fleet.url(rid)}/healthz") for rid in IDS]
    assert [r.headers["X-Mohe-Replica"] for r in responses] == IDS
    metrics = httpx.get(f"{fleet.url('r1')}/metrics").text
    assert 'mohe_owned_cameras{replica="r1"}' in metrics and "mohe_redis_up 1.0" in metrics


def test_events_on_every_replica_carry_every_cameras_frames(fleet: Fleet) -> None:
    owners = settled(fleet, "r1", CAMERAS)
    sockets = {rid: events_socket(fleet, rid) for rid in IDS}
    try:
        deadline = time.monotonic() + 6
        with ThreadPoolExecutor(len(IDS)) as pool:  # all three read at once
            futures = {rid: pool.submit(collect, ws, deadline) for rid, ws in sockets.items()}
            seen = {rid: future.result() for rid, future in futures.items()}
    finally:
        for ws in sockets.values():
            ws.close()
    for rid, events in seen.items():
        frames = [e for e in events if e.get("type") == "frame" and e.get("stream") == "source"]
        assert {e["camera"] for e in frames} == set(CAMERAS), rid
        for event in frames:  # stamped by the owner, with its lease's epoch
            assert event["owner"] == owners[event["camera"]] and event["epoch"] >= 1
        epochs_in_order(events)


def test_a_put_on_one_replica_is_served_by_another_and_a_delete_stops_it_everywhere(
    fleet: Fleet,
) -> None:
    text = profile_text("porch", fleet.clip)
    r = httpx.put(f"{fleet.url('r1')}/cameras/porch", content=text,
                  headers={"Content-Type": "application/json"}, timeout=30)
    assert r.status_code == 201, r.text
    put_at = time.monotonic()
    until(lambda: httpx.get(f"{fleet.url('r2')}/cameras/porch").status_code == 200, 2.5,
          "the PUT listed on r2")
    assert time.monotonic() - put_at < 2.5
    frame = encode(walker(1)[0])
    r = httpx.post(f"{fleet.url('r2')}/estimate?camera=porch", content=frame,
                   headers={"Content-Type": "image/jpeg"}, timeout=30)
    assert r.status_code == 200, r.text
    assert r.json()["objects"], "r2 measured nothing with the new camera"
    until(lambda: all_measured(fleet, "r3", ["porch"]), 20, "the new camera pulled")

    assert httpx.delete(f"{fleet.url('r2')}/cameras/porch", timeout=30).status_code == 204
    deleted_at = time.monotonic()
    for rid in IDS:
        url = f"{fleet.url(rid)}/cameras/porch"
        until(lambda: httpx.get(url).status_code == 404,  # noqa: B023 (called at once)
              2.5 - (time.monotonic() - deleted_at) + 0.5, f"the DELETE seen on {rid}")
    until(lambda: all("porch" not in running(fleet, rid) for rid in IDS), 3,
          "the deleted camera's source stopped everywhere")


def test_a_broken_profile_is_refused_everywhere_and_changes_nothing(fleet: Fleet) -> None:
    before = {rid: cameras(fleet, rid)["cam1"]["image_size"] for rid in IDS}
    broken = profile_text("cam1", fleet.clip).replace(f'"fx": {SCENE.intrinsics.fx}', '"fx": -5')
    assert broken != profile_text("cam1", fleet.clip)
    for rid in IDS:
        r = httpx.put(f"{fleet.url(rid)}/cameras/cam1", content=broken,
                      headers={"Content-Type": "application/json"}, timeout=30)
        assert r.status_code == 422, r.text
        assert "fx" in r.json()["detail"]
    time.sleep(1.0)
    for rid in IDS:
        entry = cameras(fleet, rid)["cam1"]
        assert entry["status"] == "ready" and entry["image_size"] == before[rid]


def test_estimate_through_nginx_reaches_every_replica(fleet: Fleet) -> None:
    frame = encode(walker(1)[0])
    seen = set()
    with httpx.Client(base_url=f"http://127.0.0.1:{fleet.nginx_port}", timeout=30) as http:
        for _ in range(30):
            r = http.post("/estimate", content=frame, headers={"Content-Type": "image/jpeg"})
            assert r.status_code == 200, r.text
            seen.add(r.headers["X-Mohe-Replica"])
            if seen == set(IDS):
                break
    assert seen == set(IDS)


@pytest.mark.slow
def test_without_redis_replicas_measure_refuse_changes_and_recover(fleet: Fleet) -> None:
    until(lambda: all_measured(fleet, "r1", CAMERAS), 30, "every camera measured")
    fleet.redis.stop()
    try:
        r = httpx.put(f"{fleet.url('r1')}/cameras/porch", content=profile_text("porch", None),
                      headers={"Content-Type": "application/json"}, timeout=30)
        assert r.status_code == 503 and r.json()["error"] == "store_unavailable", r.text
        frame = encode(walker(1)[0])
        r = httpx.post(f"{fleet.url('r2')}/estimate?camera=cam1", content=frame,
                       headers={"Content-Type": "image/jpeg"}, timeout=30)
        assert r.status_code == 200 and r.json()["objects"]  # the profiles it has
        until(lambda: httpx.get(f"{fleet.url('r3')}/readyz").status_code == 503, 5,
              "/readyz says Redis is away")
        assert httpx.get(f"{fleet.url('r1')}/cameras/porch").status_code == 404
    finally:
        fleet.redis.start()
    back = time.monotonic()
    until(lambda: all_measured(fleet, "r1", CAMERAS), TTL_S + 7, "every camera owned again")
    print(f"every camera measured again {time.monotonic() - back:.2f} s after Redis returned")
    for rid in IDS:
        url = f"{fleet.url(rid)}/readyz"
        until(lambda: httpx.get(url).status_code == 200, 5,  # noqa: B023 (called at once)
              f"{rid} ready again")
    pulled = {rid: running(fleet, rid) for rid in IDS}
    assert sum(len(p) for p in pulled.values()) == len(set().union(*pulled.values()))


@pytest.mark.slow
def test_kill_9_moves_only_the_dead_replicas_cameras_within_the_ttl(fleet: Fleet) -> None:
    owners = settled(fleet, "r1", CAMERAS)
    counts = {rid: sum(o == rid for o in owners.values()) for rid in IDS}
    victim = max(("r2", "r3"), key=lambda rid: counts[rid])  # r1 answers the polls
    moved = [c for c, o in owners.items() if o == victim]
    assert moved, f"{victim} owns nothing: {owners}"
    events = events_socket(fleet, "r1")
    fleet.procs[victim].send_signal(signal.SIGKILL)
    fleet.procs[victim].wait(timeout=10)
    killed = time.monotonic()
    # TTL, plus the source opening and one frame at 1 fps, plus a loaded machine's margin
    def taken_over() -> dict[str, str] | None:
        now = all_measured(fleet, "r1", CAMERAS)
        return now if now and victim not in now.values() else None

    now = until(taken_over, TTL_S + 7, "cameras taken over")
    handover = time.monotonic() - killed
    print(f"handover after kill -9 of {victim} ({len(moved)} cameras): {handover:.2f} s")
    for camera, owner in owners.items():
        if owner == victim:
            assert now[camera] != victim
        else:
            assert now[camera] == owner, f"{camera} moved from {owner} to {now[camera]}"
    survivors = [rid for rid in IDS if rid != victim]
    pulled = {rid: running(fleet, rid) for rid in survivors}
    assert not pulled[survivors[0]] & pulled[survivors[1]]
    seen = collect(events, time.monotonic() + 1.5)
    events.close()
    handovers = {e["camera"]: e for e in seen if e.get("type") == "handover"}
    assert set(handovers) >= set(moved), seen[-5:]
    for camera in moved:
        assert handovers[camera]["owner"] == now[camera]
    epochs_in_order(seen)


@pytest.mark.slow
def test_sigterm_hands_the_cameras_over_at_once(fleet: Fleet) -> None:
    owners = settled(fleet, "r1", CAMERAS)
    leaving = next((rid for rid in fleet.alive() if rid != "r1" and rid in owners.values()),
                   None)
    if leaving is None:
        pytest.skip(f"only r1 owns cameras now: {owners}")
    moved = [c for c, o in owners.items() if o == leaving]
    fleet.procs[leaving].terminate()
    stopped = time.monotonic()

    def taken_over() -> dict[str, str] | None:
        now = all_measured(fleet, "r1", CAMERAS)
        return now if now and leaving not in now.values() else None

    # released at once: no TTL to wait for, only the source opening and one frame at 1 fps
    now = until(taken_over, TTL_S + 2, "cameras taken over after SIGTERM")
    print(f"handover after SIGTERM of {leaving} ({len(moved)} cameras): "
          f"{time.monotonic() - stopped:.2f} s")
    # it ended by itself (uvicorn re-raises the SIGTERM it handled: -15)
    assert fleet.procs[leaving].wait(timeout=20) in (0, -signal.SIGTERM)
    assert all(now[c] != leaving for c in moved)

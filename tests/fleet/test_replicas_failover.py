"""A real fleet behind an API key, with Mosquitto: WebSocket tickets redeemed on any replica,
MQTT status per replica with its last will, each event published once, track history across
a kill, a rolling restart and a Redis restart.

Three ``python -m app serve`` replicas (lease TTL 5 s), one ``redis-server`` and one
``mosquitto`` on loopback; four cameras pull a looping clip at 1 fps. Skips, saying so, when
redis-server or mosquitto is not installed.
"""

from __future__ import annotations

import signal
import threading
import time
from collections import Counter
from collections.abc import Iterator
from typing import Any

import httpx
import orjson
import pytest
from fleet_cluster import (
    IDS,
    Fleet,
    all_measured,
    cameras,
    collect,
    epochs_in_order,
    events_socket,
    running,
    until,
    walker,
)
from fleet_cluster import settled as settle
from fleet_mqtt import Broker, Subscriber
from scenes import encode
from websockets.exceptions import InvalidStatus, WebSocketException
from websockets.sync.client import connect

TTL_S = 5
CAMERAS = [f"cam{i}" for i in range(1, 5)]
#: The two real fleets (test_replicas, test_replicas_failover) run one after the other, on
#: one pytest-xdist worker: six replicas at once would only fight over the cores.
pytestmark = pytest.mark.xdist_group("real-fleet")
KEY = "fleet-key-" + "k" * 16


@pytest.fixture(scope="module")
def broker(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Broker]:
    broker = Broker(tmp_path_factory.mktemp("mosquitto"))
    yield broker
    broker.stop()


@pytest.fixture(scope="module")
def subscriber(broker: Broker) -> Iterator[Subscriber]:
    """Subscribed before the replicas start, so it sees every message they publish."""
    sub = Subscriber(broker)
    yield sub
    sub.close()


@pytest.fixture(scope="module")
def fleet(
    tmp_path_factory: pytest.TempPathFactory, broker: Broker, subscriber: Subscriber
) -> Iterator[Fleet]:
    fleet = Fleet(tmp_path_factory.mktemp("fleet"), ttl_s=TTL_S, cameras=CAMERAS,
                  api_key=KEY, env={"MOHE_MQTT_URL": broker.url})
    try:
        fleet.start_all()
        yield fleet
    finally:
        fleet.stop()


def settled(fleet: Fleet, rid: str = "r1", timeout_s: float = 60) -> dict[str, str]:
    """camera → owner once every camera is measured and the placement has converged."""
    return settle(fleet, rid, CAMERAS, timeout_s)


def _ticket(fleet: Fleet, rid: str) -> str:
    r = httpx.post(f"{fleet.url(rid)}/ws-ticket", headers=fleet.headers, timeout=10)
    assert r.status_code == 200, r.text
    ticket: str = r.json()["ticket"]
    return ticket


def _open_with_ticket(fleet: Fleet, rid: str, ticket: str) -> None:
    """Open ``/events`` on ``rid`` with the ticket alone (as a browser does) and read its
    greeting; raises InvalidStatus when the handshake is refused."""
    with connect(fleet.ws_url(rid, "/events"), open_timeout=10,
                 subprotocols=["mohe", f"mohe.ticket.{ticket}"]) as ws:  # type: ignore[list-item]
        assert ws.subprotocol == "mohe"
        assert orjson.loads(ws.recv(timeout=10))["type"] == "subscribed"


def _refusal(fleet: Fleet, rid: str, ticket: str) -> tuple[int, dict[str, Any]]:
    with pytest.raises(InvalidStatus) as refused:
        _open_with_ticket(fleet, rid, ticket)
    response = refused.value.response
    return response.status_code, orjson.loads(response.body or b"{}")


def test_a_ticket_from_one_replica_is_accepted_once_on_another(fleet: Fleet) -> None:
    ticket = _ticket(fleet, "r1")
    _open_with_ticket(fleet, "r2", ticket)
    status, body = _refusal(fleet, "r3", ticket)
    assert status == 401 and body["error"] == "unauthorized", body
    status, _ = _refusal(fleet, "r1", ticket)  # nor on the replica that issued it
    assert status == 401
    # a socket without ticket or key is refused; a fresh ticket works on the issuer too
    with pytest.raises(InvalidStatus):
        connect(fleet.ws_url("r2", "/events"), open_timeout=10)
    _open_with_ticket(fleet, "r1", _ticket(fleet, "r1"))


def _frames_by_key(messages: list[tuple[str, bytes]]) -> Counter[tuple[str, str, int, int]]:
    """(camera, owner, epoch, seq) of every pulled frame published on MQTT, counted."""
    counts: Counter[tuple[str, str, int, int]] = Counter()
    for topic, payload in messages:
        if not topic.endswith("/frame"):
            continue
        event = orjson.loads(payload)
        if event.get("stream") == "source":
            assert "epoch" in event, f"a pulled frame without its lease epoch: {event}"
            counts[(event["camera"], event["owner"], event["epoch"], event["seq"])] += 1
    return counts


def _stream_to(fleet: Fleet, rid: str, camera: str) -> None:
    """Six frames of a walking person through ``/stream`` on ``rid``; closing the stream
    ends its tracks."""
    frames = [encode(f) for f in walker(6)]
    with connect(fleet.ws_url(rid, f"/stream?camera={camera}"), max_size=None,
                 open_timeout=10, additional_headers=fleet.headers) as ws:
        for jpeg in frames:
            ws.send(jpeg)
            orjson.loads(ws.recv(timeout=60))


def _ended(fleet: Fleet, rid: str, camera: str) -> list[dict[str, Any]]:
    body = fleet.get(rid, f"/cameras/{camera}/tracks").json()
    rows: list[dict[str, Any]] = body["tracks"]
    return [t for t in rows if t.get("ended")]


@pytest.mark.slow
def test_kill_9_marks_only_that_replica_offline_events_go_out_once_and_tracks_stay(
    fleet: Fleet, subscriber: Subscriber
) -> None:
    owners = settled(fleet)
    for rid in IDS:  # each replica's own retained status; the service's too
        subscriber.wait_last(f"mohe/replicas/{rid}/status", b"online", 20)
    assert subscriber.last("mohe/status") == b"online"

    counts = Counter(owners.values())
    victim = max(("r2", "r3"), key=lambda rid: counts[rid])  # r1 answers the polls
    moved = sorted(c for c, o in owners.items() if o == victim)
    assert moved, f"{victim} owns nothing: {owners}"
    # tracks that end on the victim before it dies (its stream closes: they end at once)
    _stream_to(fleet, victim, moved[0])
    before = until(lambda: [t for t in _ended(fleet, "r1", moved[0])
                            if t["owner"] == victim and t["stream"] != "source"],
                   10, "the tracks ended on the victim, in Redis")

    t0 = time.monotonic()
    fleet.procs[victim].send_signal(signal.SIGKILL)
    fleet.procs[victim].wait(timeout=10)
    subscriber.wait_last(f"mohe/replicas/{victim}/status", b"offline", 10)  # its last will

    def taken_over() -> dict[str, str] | None:
        now = all_measured(fleet, "r1", CAMERAS)
        return now if now and victim not in now.values() else None

    now = until(taken_over, TTL_S + 15, "the victim's cameras measured by new owners")
    time.sleep(2.0)  # a few frames of the new owners
    messages = subscriber.since(t0)
    survivors = [rid for rid in IDS if rid != victim]
    for rid in survivors:
        assert subscriber.last(f"mohe/replicas/{rid}/status") == b"online"
    assert subscriber.last("mohe/status") == b"online", "one dead replica is not the service"

    # each frame reached the broker once, from its camera's owner at that epoch
    frames = _frames_by_key(subscriber.since(0))
    twice = {key: n for key, n in frames.items() if n > 1}
    assert not twice, f"published more than once: {twice}"
    after = _frames_by_key(messages)
    for camera in moved:
        assert any(c == camera and o == now[camera] for c, o, _, _ in after), camera
    handovers = [orjson.loads(p) for t, p in messages if t.endswith("/handover")]
    assert {h["camera"] for h in handovers} >= set(moved)
    once = Counter((h["camera"], h["epoch"]) for h in handovers)  # one per acquisition
    assert set(once.values()) == {1}, handovers

    # the tracks the victim ended are still listed, on every survivor
    for rid in survivors:
        listed = {(t["epoch"], t["track_id"]) for t in _ended(fleet, rid, moved[0])}
        assert {(t["epoch"], t["track_id"]) for t in before} <= listed, rid

    fleet.start(victim)  # back for the next tests
    fleet.wait_ready(victim)
    subscriber.wait_last(f"mohe/replicas/{victim}/status", b"online", 20)


class Watch:
    """Every replica's ``/events`` read at once, each socket reopened when its replica
    restarts, so that the union holds every source frame of the fleet."""

    def __init__(self, fleet: Fleet) -> None:
        self.fleet = fleet
        self.frames: dict[tuple[str, str, int, int], dict[str, Any]] = {}
        self.handovers: dict[tuple[str, int], dict[str, Any]] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._read, args=(rid,), daemon=True)
                         for rid in IDS]
        for thread in self._threads:
            thread.start()

    def _read(self, rid: str) -> None:
        while not self._stop.is_set():
            try:
                ws = events_socket(self.fleet, rid)
            except (OSError, WebSocketException, TimeoutError, AssertionError):
                time.sleep(0.2)
                continue
            try:
                while not self._stop.is_set():
                    for event in collect(ws, time.monotonic() + 0.5):
                        if event.get("type") == "frame" and event.get("stream") == "source":
                            key = (event["camera"], event["owner"], event["epoch"],
                                   event["seq"])
                            with self._lock:
                                self.frames[key] = event
                        elif event.get("type") == "handover":
                            with self._lock:
                                self.handovers[(event["camera"], event["epoch"])] = event
            except (OSError, WebSocketException):
                pass
            finally:
                ws.close()

    def stop(self) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=5)

    def gaps(self) -> tuple[dict[str, float], dict[str, float]]:
        """Per camera, the longest time between two frames measured (their ``time``) across
        a change of epoch (a handover), and within one epoch (how far the machine fell
        behind the clip's 1 fps, whatever the fleet did)."""
        with self._lock:
            events = sorted(self.frames.values(), key=lambda e: e["time"])
        across: dict[str, float] = {}
        within: dict[str, float] = {}
        last: dict[str, dict[str, Any]] = {}
        for event in events:
            camera = event["camera"]
            before = last.get(camera)
            last[camera] = event
            if before is None:
                continue
            gap = float(event["time"]) - float(before["time"])
            into = across if event["epoch"] != before["epoch"] else within
            into[camera] = max(into.get(camera, 0.0), gap)
        return across, within


def _pulled_once(fleet: Fleet) -> None:
    """No camera's source runs on two live replicas."""
    pulled = {rid: running(fleet, rid) for rid in fleet.alive()}
    seen: Counter[str] = Counter(c for cams in pulled.values() for c in cams)
    assert all(n == 1 for n in seen.values()), f"pulled twice: {pulled}"


@pytest.mark.slow
def test_a_rolling_restart_keeps_every_camera_measured_without_gaps_or_duplicates(
    fleet: Fleet,
) -> None:
    settled(fleet)
    watch = Watch(fleet)
    away: dict[str, tuple[float, float]] = {}  # replica → wall times of SIGTERM and restart
    try:
        time.sleep(2.0)
        for rid in IDS:  # SIGTERM and restart, one by one, as a Deployment's update does
            stopped = time.time()
            fleet.procs[rid].terminate()
            assert fleet.procs[rid].wait(timeout=30) in (0, -signal.SIGTERM)
            poll = next(r for r in IDS if r != rid)
            _pulled_once(fleet)
            away[rid] = (stopped, time.time())
            fleet.start(rid)
            fleet.wait_ready(rid)
            settled(fleet, poll)
            _pulled_once(fleet)
        time.sleep(2.0)
    finally:
        watch.stop()
    owners = settled(fleet)
    assert set(owners) == set(CAMERAS)
    _pulled_once(fleet)
    with watch._lock:
        frames = sorted(watch.frames.values(), key=lambda e: e["time"])
        handovers = list(watch.handovers.values())
    epochs_in_order(frames)
    # a stopped replica takes nothing until it is back
    for event in handovers:
        stopped, restarted = away[event["owner"]]
        assert not stopped + 2.0 <= event["time"] <= restarted, f"taken while away: {event}"
    across, within = watch.gaps()
    print("longest gap per camera across a handover:",
          {c: round(g, 2) for c, g in sorted(across.items())},
          "and within an epoch:", {c: round(g, 2) for c, g in sorted(within.items())})
    assert set(across) == set(CAMERAS), "every camera moved at least once"
    # 3 s where the machine keeps up with the clip (1 s between frames). On a machine that
    # falls behind, a gap across a handover spans two late frames (the old owner's last,
    # the new owner's first): each may come as late as the latest within an epoch.
    behind_s = max(0.0, max(within.values(), default=1.0) - 1.0)
    assert max(across.values()) <= 3.0 + 2 * behind_s, (across, within)


@pytest.mark.slow
def test_a_redis_restart_has_every_camera_owned_again_within_the_ttl(fleet: Fleet) -> None:
    settled(fleet)
    fleet.redis.stop()
    try:
        # tickets cannot be issued or checked: a clear 503, not a hang
        t0 = time.monotonic()
        r = httpx.post(f"{fleet.url('r1')}/ws-ticket", headers=fleet.headers, timeout=10)
        assert r.status_code == 503 and r.json()["error"] == "ticket_store_unavailable", r.text
        status, body = _refusal(fleet, "r2", "A" * 32)
        assert status == 503 and body["error"] == "ticket_store_unavailable", body
        assert time.monotonic() - t0 < 6.0
    finally:
        fleet.redis.start()
    back = time.monotonic()

    def owned() -> bool:
        seen = cameras(fleet, "r2")
        return all(seen[c]["owner"] in IDS for c in CAMERAS)

    until(owned, TTL_S + 1, "every camera owned again after Redis returned")
    print(f"every camera owned again {time.monotonic() - back:.2f} s after Redis returned")
    settled(fleet, "r3", TTL_S + 15)
    _pulled_once(fleet)
    _open_with_ticket(fleet, "r3", _ticket(fleet, "r2"))

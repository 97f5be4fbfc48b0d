"""A real fleet on loopback: one ``redis-server``, three ``python -m app serve`` replicas
(lease TTL 3 s) and nginx in front. The cameras pull a looping clip at 1 fps.

Skips, saying so, when redis-server or nginx is not installed.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import httpx
import orjson
import pytest
from fleet_redis import RedisServer
from scenes import encode, scene_profile
from support import REPO, free_port
from videos import walking_person_frames, write_video
from websockets.sync.client import ClientConnection, connect

from app.camera.profile import SourceOptions
from app.camera.store import profile_json

TTL_S = 3
CAMERAS = [f"cam{i}" for i in range(1, 6)]
IDS = ["r1", "r2", "r3"]
NGINX_CONF = REPO / "deploy" / "fleet" / "nginx.conf"
LIVE = ("live", "behind")


def _nginx() -> str:
    exe = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)
    if exe is None:
        pytest.skip("nginx is not installed (apt-get install nginx)")
    return exe


def _profile_text(camera: str, clip: Path | None) -> str:
    update: dict[str, Any] = {"id": camera}
    if clip is not None:
        update["source"] = SourceOptions(url=str(clip), fps=1, loop=True).model_dump()
    return profile_json(scene_profile().model_copy(update=update), camera)


class Fleet:
    """Three replicas, their Redis and nginx; a replica may be killed and started again."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.nginx_exe = _nginx()
        self.redis = RedisServer(folder, appendonly=True)  # survives a restart
        self.seed = folder / "calibrations"
        (self.seed / "media").mkdir(parents=True)
        self.clip = write_video(self.seed / "media" / "walk.mp4", walking_person_frames(6), 5)
        for camera in CAMERAS:
            (self.seed / f"{camera}.json").write_text(_profile_text(camera, self.clip))
        (self.seed / "scene.json").write_text(_profile_text("scene", None))
        self.ports = {rid: free_port() for rid in IDS}
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.nginx: subprocess.Popen[bytes] | None = None
        self.nginx_port = free_port()

    def url(self, rid: str) -> str:
        return f"http://127.0.0.1:{self.ports[rid]}"

    def start(self, rid: str) -> None:
        env = {k: v for k, v in os.environ.items() if not k.startswith("MOHE_")}
        env.update({
            "MOHE_HOST": "127.0.0.1", "MOHE_PORT": str(self.ports[rid]),
            "MOHE_CALIBRATIONS": str(self.seed), "MOHE_REDIS_URL": self.redis.url,
            "MOHE_LEASE_TTL_S": str(TTL_S), "MOHE_REPLICA_ID": rid,
            "MOHE_DEFAULT_CAMERA": "scene", "MOHE_INFERENCE_WORKERS": "1",
            "MOHE_LOG_LEVEL": "info", "PYTHONUNBUFFERED": "1",
        })
        log = (self.folder / f"{rid}.log").open("ab")
        self.procs[rid] = subprocess.Popen(
            [sys.executable, "-m", "app", "serve"], cwd=REPO, env=env,
            stdout=log, stderr=subprocess.STDOUT,
        )

    def wait_ready(self, rid: str, timeout_s: float = 120.0) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            proc = self.procs[rid]
            assert proc.poll() is None, f"{rid} exited: {self.log(rid)[-3000:]}"
            try:
                if httpx.get(f"{self.url(rid)}/readyz", timeout=2).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, f"{rid} never ready: {self.log(rid)[-3000:]}"
            time.sleep(0.2)

    def log(self, rid: str) -> str:
        return (self.folder / f"{rid}.log").read_text(errors="replace")

    def start_nginx(self) -> None:
        text = NGINX_CONF.read_text()
        for i, rid in enumerate(IDS, start=1):
            text = text.replace(f"server mohe-{i}:8000", f"server 127.0.0.1:{self.ports[rid]}")
        text = text.replace("listen 80;", f"listen 127.0.0.1:{self.nginx_port};")
        text = text.replace("worker_processes auto;", "worker_processes 1;")
        text = text.replace("access_log /dev/stdout;", "access_log off;")
        prefix = self.folder / "nginx"
        (prefix / "logs").mkdir(parents=True)
        conf = prefix / "nginx.conf"
        conf.write_text(text)
        self.nginx = subprocess.Popen(
            [self.nginx_exe, "-p", str(prefix), "-c", str(conf),
             "-g", f"daemon off; pid {prefix}/nginx.pid;"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + 10
        while True:
            try:
                httpx.get(f"http://127.0.0.1:{self.nginx_port}/healthz", timeout=2)
                return
            except httpx.TransportError:
                assert time.monotonic() < deadline, "nginx did not listen"
                time.sleep(0.1)

    def alive(self) -> list[str]:
        return [rid for rid, p in self.procs.items() if p.poll() is None]

    def stop(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.terminate()
        for proc in self.procs.values():
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
        if self.nginx is not None:
            self.nginx.terminate()
            self.nginx.wait(timeout=10)
        self.redis.stop()


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Fleet]:
    if shutil.which("redis-server") is None:
        pytest.skip("redis-server is not installed (apt-get install redis-server)")
    fleet = Fleet(tmp_path_factory.mktemp("fleet"))
    fleet.redis.start()
    try:
        for rid in IDS:
            fleet.start(rid)
        for rid in IDS:
            fleet.wait_ready(rid)
        fleet.start_nginx()
        yield fleet
    finally:
        fleet.stop()


def cameras(fleet: Fleet, rid: str) -> dict[str, dict[str, Any]]:
    body = httpx.get(f"{fleet.url(rid)}/cameras", timeout=5).json()
    return {c["id"]: c for c in body["cameras"]}


_STATE = re.compile(r'^mohe_source_state\{camera="([^"]+)",state="([a-z]+)"\} 1\.0$', re.M)


def running(fleet: Fleet, rid: str) -> set[str]:
    """The cameras whose source runs in replica ``rid`` (its own metrics)."""
    text = httpx.get(f"{fleet.url(rid)}/metrics", timeout=5).text
    return {cam for cam, state in _STATE.findall(text) if state != "stopped"}


def until(test: Callable[[], Any], timeout_s: float, what: str) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        got = test()
        if got:
            return got
        assert time.monotonic() < deadline, f"not within {timeout_s} s: {what}"
        time.sleep(0.1)


def all_measured(fleet: Fleet, rid: str, wanted: list[str]) -> dict[str, str] | None:
    """camera → owner once each of ``wanted`` has an owner whose source measured a frame."""
    seen = cameras(fleet, rid)
    out = {}
    for camera in wanted:
        entry = seen.get(camera)
        if entry is None or entry["owner"] is None or not entry["source"]:
            return None
        if entry["source"]["state"] not in LIVE or entry["source"]["frames_measured"] < 1:
            return None
        out[camera] = entry["owner"]
    return out


def test_every_camera_is_pulled_by_exactly_one_replica(fleet: Fleet) -> None:
    owners = until(lambda: all_measured(fleet, "r1", CAMERAS), 40, "every camera measured")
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


def _events(fleet: Fleet, rid: str) -> ClientConnection:
    ws = connect(fleet.url(rid).replace("http://", "ws://") + "/events", open_timeout=10,
                 max_queue=None)
    assert orjson.loads(ws.recv(timeout=10))["type"] == "subscribed"
    return ws


def _collect(ws: ClientConnection, until_s: float) -> list[dict[str, Any]]:
    got = []
    while (left := until_s - time.monotonic()) > 0:
        try:
            got.append(orjson.loads(ws.recv(timeout=left)))
        except TimeoutError:
            break
    return got


def _epochs_in_order(events: list[dict[str, Any]]) -> None:
    """No frame of an older epoch after the first frame of a newer one, per camera."""
    newest: dict[str, int] = {}
    for event in events:
        if event.get("type") == "frame" and event.get("stream") == "source":
            camera, epoch = event["camera"], event["epoch"]
            assert epoch >= newest.get(camera, 0), f"{camera}: epoch {epoch} after a newer one"
            newest[camera] = epoch


def test_events_on_every_replica_carry_every_cameras_frames(fleet: Fleet) -> None:
    owners = until(lambda: all_measured(fleet, "r1", CAMERAS), 30, "every camera measured")
    sockets = {rid: _events(fleet, rid) for rid in IDS}
    try:
        deadline = time.monotonic() + 6
        with ThreadPoolExecutor(len(IDS)) as pool:  # all three read at once
            futures = {rid: pool.submit(_collect, ws, deadline) for rid, ws in sockets.items()}
            seen = {rid: future.result() for rid, future in futures.items()}
    finally:
        for ws in sockets.values():
            ws.close()
    for rid, events in seen.items():
        frames = [e for e in events if e.get("type") == "frame" and e.get("stream") == "source"]
        assert {e["camera"] for e in frames} == set(CAMERAS), rid
        for event in frames:  # stamped by the owner, with its lease's epoch
            assert event["owner"] == owners[event["camera"]] and event["epoch"] >= 1
        _epochs_in_order(events)


def test_a_put_on_one_replica_is_served_by_another_and_a_delete_stops_it_everywhere(
    fleet: Fleet,
) -> None:
    text = _profile_text("porch", fleet.clip)
    r = httpx.put(f"{fleet.url('r1')}/cameras/porch", content=text,
                  headers={"Content-Type": "application/json"}, timeout=30)
    assert r.status_code == 201, r.text
    put_at = time.monotonic()
    until(lambda: httpx.get(f"{fleet.url('r2')}/cameras/porch").status_code == 200, 2.5,
          "the PUT listed on r2")
    assert time.monotonic() - put_at < 2.5
    frame = encode(walking_person_frames(1)[0])
    r = httpx.post(f"{fleet.url('r2')}/estimate?camera=porch", content=frame,
                   headers={"Content-Type": "image/jpeg"}, timeout=30)
    assert r.status_code == 200, r.text
    assert r.json()["objects"], "r2 measured nothing with the new camera"
    until(lambda: all_measured(fleet, "r3", ["porch"]), 20, "the new camera pulled")

    assert httpx.delete(f"{fleet.url('r2')}/cameras/porch", timeout=30).status_code == 204
    deleted_at = time.monotonic()
    for rid in IDS:
        until(lambda rid=rid: httpx.get(f"{fleet.url(rid)}/cameras/porch").status_code == 404,
              2.5 - (time.monotonic() - deleted_at) + 0.5, f"the DELETE seen on {rid}")
    until(lambda: all("porch" not in running(fleet, rid) for rid in IDS), 3,
          "the deleted camera's source stopped everywhere")


def test_a_broken_profile_is_refused_everywhere_and_changes_nothing(fleet: Fleet) -> None:
    before = {rid: cameras(fleet, rid)["cam1"]["image_size"] for rid in IDS}
    broken = _profile_text("cam1", fleet.clip).replace('"fx": 1000.0', '"fx": -5')
    assert broken != _profile_text("cam1", fleet.clip)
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
    frame = encode(walking_person_frames(1)[0])
    seen = set()
    with httpx.Client(base_url=f"http://127.0.0.1:{fleet.nginx_port}", timeout=30) as http:
        for _ in range(30):
            r = http.post("/estimate", content=frame, headers={"Content-Type": "image/jpeg"})
            assert r.status_code == 200, r.text
            seen.add(r.headers["X-Mohe-Replica"])
            if seen == set(IDS):
                break
    assert seen == set(IDS)


def test_without_redis_replicas_measure_refuse_changes_and_recover(fleet: Fleet) -> None:
    until(lambda: all_measured(fleet, "r1", CAMERAS), 30, "every camera measured")
    fleet.redis.stop()
    try:
        r = httpx.put(f"{fleet.url('r1')}/cameras/porch", content=_profile_text("porch", None),
                      headers={"Content-Type": "application/json"}, timeout=30)
        assert r.status_code == 503 and r.json()["error"] == "store_unavailable", r.text
        frame = encode(walking_person_frames(1)[0])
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
        until(lambda rid=rid: httpx.get(f"{fleet.url(rid)}/readyz").status_code == 200, 5,
              f"{rid} ready again")
    pulled = {rid: running(fleet, rid) for rid in IDS}
    assert sum(len(p) for p in pulled.values()) == len(set().union(*pulled.values()))


def test_kill_9_moves_only_the_dead_replicas_cameras_within_the_ttl(fleet: Fleet) -> None:
    owners = until(lambda: all_measured(fleet, "r1", CAMERAS), 30, "every camera measured")
    counts = {rid: sum(o == rid for o in owners.values()) for rid in IDS}
    victim = max(("r2", "r3"), key=lambda rid: counts[rid])  # r1 answers the polls
    moved = [c for c, o in owners.items() if o == victim]
    assert moved, f"{victim} owns nothing: {owners}"
    events = _events(fleet, "r1")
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
    seen = _collect(events, time.monotonic() + 1.5)
    events.close()
    handovers = {e["camera"]: e for e in seen if e.get("type") == "handover"}
    assert set(handovers) >= set(moved), seen[-5:]
    for camera in moved:
        assert handovers[camera]["owner"] == now[camera]
    _epochs_in_order(seen)


def test_sigterm_hands_the_cameras_over_at_once(fleet: Fleet) -> None:
    owners = until(lambda: all_measured(fleet, "r1", CAMERAS), 30, "every camera measured")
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

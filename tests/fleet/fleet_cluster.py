"""A real fleet on loopback for the replica tests: one ``redis-server`` (AOF, so it survives
a restart), three ``python -m app serve`` replicas with a short lease TTL, and nginx in front
on demand. The cameras pull a looping clip at 1 fps, of the scene camera at 640×360 (`SCENE`:
the fleet's ownership and handovers are under test, not the detector, and a quarter of the
pixels is a quarter of the decoding and well under half the detecting of each frame).

Skips, saying so, when redis-server or nginx is not installed. Waits are on conditions
(``until``) with generous bounds, except where the timing is the property under test.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import numpy.typing as npt
import orjson
import pytest
from fleet_redis import RedisServer
from scenes import scene_profile
from support import REPO, free_port, service_env
from videos import walking_person_frames, write_video
from websockets.sync.client import ClientConnection, connect

from app.camera.profile import SourceOptions
from app.camera.store import profile_json

IDS = ["r1", "r2", "r3"]
NGINX_CONF = REPO / "deploy" / "fleet" / "nginx.conf"
#: Source states of a camera that is being measured.
LIVE = ("live", "behind")
#: The fleet's cameras: the scene camera, at half size.
SCENE = scene_profile(scale=0.5)
_STATE = re.compile(r'^mohe_source_state\{camera="([^"]+)",state="([a-z]+)"\} 1\.0$', re.M)


def nginx_binary() -> str:
    exe = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)
    if exe is None:
        pytest.skip("nginx is not installed (apt-get install nginx)")
    return exe


def walker(count: int) -> list[npt.NDArray[np.uint8]]:
    """``count`` frames of the fleet's camera (`SCENE`) with a person walking toward it."""
    return walking_person_frames(count, SCENE)


def profile_text(camera: str, clip: Path | None) -> str:
    """The fleet's camera profile under ``camera``, pulling ``clip`` at 1 fps if given."""
    update: dict[str, Any] = {"id": camera}
    if clip is not None:
        update["source"] = SourceOptions(url=str(clip), fps=1, loop=True).model_dump()
    return profile_json(SCENE.model_copy(update=update), camera)


class Fleet:
    """Three replicas, their Redis and (optionally) nginx; a replica may be killed, stopped
    and started again, and Redis restarted."""

    def __init__(
        self, folder: Path, *, ttl_s: float, cameras: Sequence[str],
        env: Mapping[str, str] | None = None, api_key: str | None = None,
    ) -> None:
        if shutil.which("redis-server") is None:
            pytest.skip("redis-server is not installed (apt-get install redis-server)")
        self.folder = folder
        self.ttl_s = ttl_s
        self.camera_ids = list(cameras)
        self.extra_env = dict(env or {})
        self.api_key = api_key
        self.headers = {"X-API-Key": api_key} if api_key else {}
        self.redis = RedisServer(folder, appendonly=True)  # survives a restart
        self.seed = folder / "calibrations"
        (self.seed / "media").mkdir(parents=True)
        self.clip = write_video(self.seed / "media" / "walk.mp4", walker(6), 5)
        for camera in self.camera_ids:
            (self.seed / f"{camera}.json").write_text(profile_text(camera, self.clip))
        (self.seed / "scene.json").write_text(profile_text("scene", None))
        self.ports = {rid: free_port() for rid in IDS}
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.nginx: subprocess.Popen[bytes] | None = None
        self.nginx_port = free_port()

    def url(self, rid: str) -> str:
        return f"http://127.0.0.1:{self.ports[rid]}"

    def ws_url(self, rid: str, path: str) -> str:
        return self.url(rid).replace("http://", "ws://") + path

    def get(self, rid: str, path: str, **kw: Any) -> httpx.Response:
        return httpx.get(f"{self.url(rid)}{path}", headers=self.headers, timeout=10, **kw)

    def start(self, rid: str) -> None:
        env = service_env()
        env.update({
            "MOHE_HOST": "127.0.0.1", "MOHE_PORT": str(self.ports[rid]),
            "MOHE_CALIBRATIONS": str(self.seed), "MOHE_REDIS_URL": self.redis.url,
            "MOHE_LEASE_TTL_S": f"{self.ttl_s:g}", "MOHE_REPLICA_ID": rid,
            "MOHE_DEFAULT_CAMERA": "scene", "MOHE_INFERENCE_WORKERS": "1",
            "MOHE_LOG_LEVEL": "info", "PYTHONUNBUFFERED": "1",
        })
        if self.api_key:
            env["MOHE_API_KEY"] = self.api_key
        env.update(self.extra_env)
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

    def start_all(self) -> None:
        self.redis.start()
        for rid in IDS:
            self.start(rid)
        for rid in IDS:
            self.wait_ready(rid)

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
            [nginx_binary(), "-p", str(prefix), "-c", str(conf),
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
                proc.wait(timeout=10)
        if self.nginx is not None:
            self.nginx.terminate()
            self.nginx.wait(timeout=10)
        self.redis.stop()


def cameras(fleet: Fleet, rid: str) -> dict[str, dict[str, Any]]:
    body = fleet.get(rid, "/cameras").json()
    return {c["id"]: c for c in body["cameras"]}


def running(fleet: Fleet, rid: str) -> set[str]:
    """The cameras whose source runs in replica ``rid`` (its own metrics)."""
    text = fleet.get(rid, "/metrics").text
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


def settled(
    fleet: Fleet, rid: str, wanted: list[str], timeout_s: float = 60.0
) -> dict[str, str]:
    """camera → owner once every camera of ``wanted`` is measured and the placement has
    converged: each live replica owns its share, to within one camera (a replica that just
    joined takes its share after the hold-off). Tests that then watch owners are not
    disturbed by a rebalance still under way, however slow a loaded machine makes it."""

    def converged() -> dict[str, str] | None:
        owners = all_measured(fleet, rid, wanted)
        if owners is None:
            return None
        counts = [sum(o == r for o in owners.values()) for r in fleet.alive()]
        return owners if max(counts) - min(counts) <= 1 else None

    owners: dict[str, str] = until(converged, timeout_s, "every camera measured, balanced")
    return owners


def events_socket(fleet: Fleet, rid: str) -> ClientConnection:
    """``WS /events`` on ``rid``, past its ``subscribed`` greeting."""
    ws = connect(fleet.ws_url(rid, "/events"), open_timeout=10, max_queue=None,
                 additional_headers=fleet.headers)
    assert orjson.loads(ws.recv(timeout=10))["type"] == "subscribed"
    return ws


def collect(ws: ClientConnection, until_s: float) -> list[dict[str, Any]]:
    """Every event ``ws`` gets until the monotonic time ``until_s``."""
    got = []
    while (left := until_s - time.monotonic()) > 0:
        try:
            got.append(orjson.loads(ws.recv(timeout=left)))
        except TimeoutError:
            break
    return got


def epochs_in_order(events: list[dict[str, Any]]) -> None:
    """No frame of an older epoch after the first frame of a newer one, per camera."""
    newest: dict[str, int] = {}
    for event in events:
        if event.get("type") == "frame" and event.get("stream") == "source":
            camera, epoch = event["camera"], event["epoch"]
            assert epoch >= newest.get(camera, 0), f"{camera}: epoch {epoch} after a newer one"
            newest[camera] = epoch

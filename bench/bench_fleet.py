"""A fleet on this machine: redis-server and 1, 2, then 3 `mohe serve` replicas, 6 cameras.

    python -m bench.bench_fleet            # lease TTL 10 s (the default), 5 kills, ~4 min
    python -m bench.bench_fleet --quick    # lease TTL 3 s, shorter windows, 2 kills, ~2 min

The cameras pull a looping 1280x720 clip at 10 fps each (60 frames/s asked for: more than
this machine measures, so the replicas are saturated). Each replica runs the detector
with one ONNX Runtime thread (``MOHE_THREADS=1``), i.e. one core, as a pod with a 1-CPU limit
would. Measures:

* frames measured per second, summed over the replicas, with 1, 2 and 3 replicas (counted
  from the frame events in the fleet's Redis stream over a fixed window);
* handover after ``kill -9`` of the replica owning the most cameras: seconds until each of
  its cameras has a frame measured by another replica (p50 and max over the kills);
* Redis commands per camera per second (INFO commandstats deltas over a quiet window:
  lease renewals, heartbeats, source status, events) and Redis memory per camera (MEMORY
  USAGE of its keys), plus one event in the capped stream;
* the projection to 1,000 cameras: Redis commands per second and memory.

Skips, saying so, without redis-server (the Debian package).
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import orjson
import psutil
import redis

from app.core.config import Settings
from app.fleet.client import DEFAULT_PREFIX
from app.fleet.events import EVENTS_CAP, events_key
from bench._common import REPO, print_table, write_json

sys.path[:0] = [str(REPO / "tests"), str(REPO / "tests" / "fleet")]

CAMERAS = [f"cam{i}" for i in range(1, 7)]
IDS = ["r1", "r2", "r3"]
CAMERA_FPS = 10
#: Cameras in the projection, and the rate each is assumed to be measured at there.
PROJECTED_CAMERAS = 1000
PROJECTED_FPS = 1.0
#: Redis commands that carry the events (written by the owner, read by every replica).
EVENT_COMMANDS = ("xadd", "xread", "xrange", "xrevrange")
LIVE = ("live", "behind")


@dataclass(frozen=True)
class Plan:
    """How long each part runs."""

    ttl_s: float
    window_s: float
    kills: int

    @property
    def hold_off_s(self) -> float:
        return 2 * self.ttl_s


#: Windows span whole lease rounds ((TTL - 2) / 3 s) and source status writes (TTL / 3 s),
#: so the timer-paced commands count without a partial round: 5 and 4 of them at TTL 10.
FULL = Plan(ttl_s=10.0, window_s=40 / 3, kills=5)
QUICK = Plan(ttl_s=3.0, window_s=6.0, kills=2)


class Fleet:
    """redis-server and the replicas, each a ``python -m app serve`` of its own."""

    def __init__(self, folder: Path, ttl_s: float) -> None:
        from fleet_redis import RedisServer
        from scenes import scene_profile
        from support import free_port
        from videos import walking_person_frames, write_video

        from app.camera.profile import SourceOptions
        from app.camera.store import profile_json

        self.folder = folder
        self.ttl_s = ttl_s
        self.redis = RedisServer(folder)
        self.seed = folder / "calibrations"
        (self.seed / "media").mkdir(parents=True)
        clip = write_video(self.seed / "media" / "walk.mp4", walking_person_frames(20),
                           CAMERA_FPS)
        scene = scene_profile()
        for camera in CAMERAS:
            source = SourceOptions(url=str(clip), fps=CAMERA_FPS, loop=True).model_dump()
            profile = scene.model_copy(update={"id": camera, "source": source})
            (self.seed / f"{camera}.json").write_text(profile_json(profile, camera))
        (self.seed / "scene.json").write_text(profile_json(scene, "scene"))
        self.ports = {rid: free_port() for rid in IDS}
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

    def url(self, rid: str) -> str:
        return f"http://127.0.0.1:{self.ports[rid]}"

    def start(self, rid: str) -> None:
        env = {k: v for k, v in os.environ.items() if not k.startswith("MOHE_")}
        env.update({
            "MOHE_HOST": "127.0.0.1", "MOHE_PORT": str(self.ports[rid]),
            "MOHE_CALIBRATIONS": str(self.seed), "MOHE_REDIS_URL": self.redis.url,
            "MOHE_LEASE_TTL_S": f"{self.ttl_s:g}", "MOHE_REPLICA_ID": rid,
            "MOHE_DEFAULT_CAMERA": "scene", "MOHE_THREADS": "1",
            "MOHE_INFERENCE_WORKERS": "1", "MOHE_LOG_LEVEL": "warning",
        })
        log = (self.folder / f"{rid}.log").open("ab")
        self.procs[rid] = subprocess.Popen([sys.executable, "-m", "app", "serve"], cwd=REPO,
                                           env=env, stdout=log, stderr=subprocess.STDOUT)

    def alive(self) -> list[str]:
        return [rid for rid, p in self.procs.items() if p.poll() is None]

    def ready(self, rid: str) -> bool:
        if self.procs[rid].poll() is not None:
            log = (self.folder / f"{rid}.log").read_text(errors="replace")
            raise RuntimeError(f"replica {rid} exited: {log[-2000:]}")
        try:
            return httpx.get(f"{self.url(rid)}/readyz", timeout=2).status_code == 200
        except httpx.TransportError:
            return False

    def kill(self, rid: str) -> float:
        """``kill -9`` the replica; the time it died (``time.time()``)."""
        self.procs[rid].send_signal(signal.SIGKILL)
        self.procs[rid].wait(timeout=10)
        return time.time()

    def stop(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.terminate()
        for proc in self.procs.values():
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        self.redis.stop()


def until(test: Any, timeout_s: float, what: str) -> Any:
    """``test()``'s first truthy answer, polled every 0.2 s; RuntimeError after the timeout."""
    deadline = time.monotonic() + timeout_s
    while True:
        got = test()
        if got:
            return got
        if time.monotonic() > deadline:
            raise RuntimeError(f"not within {timeout_s:g} s: {what}")
        time.sleep(0.2)


def measured_owners(fleet: Fleet, via: str) -> dict[str, str] | None:
    """camera -> owner once every camera has an owner whose source measured a frame
    (``GET /cameras`` of replica ``via``, which shows every camera's owner and status)."""
    try:
        body = httpx.get(f"{fleet.url(via)}/cameras", timeout=5).json()
    except (httpx.TransportError, ValueError):
        return None
    seen = {c["id"]: c for c in body.get("cameras", [])}
    out = {}
    for camera in CAMERAS:
        entry = seen.get(camera) or {}
        source = entry.get("source") or {}
        if not entry.get("owner") or source.get("state") not in LIVE \
                or source.get("frames_measured", 0) < 1:
            return None
        out[camera] = str(entry["owner"])
    return out


def redis_now(client: redis.Redis) -> float:
    seconds, micros = client.time()
    return float(seconds) + float(micros) / 1e6


def frame_events(client: redis.Redis, since: float, until_s: float) -> list[tuple[float, Any]]:
    """(time, event) of the source frames in the events stream between two Redis times."""
    entries = client.xrange(events_key(), min=str(int(since * 1000)),
                            max=str(int(until_s * 1000)))
    return _frames(entries)


def _frames(entries: Any) -> list[tuple[float, Any]]:
    """(time, event) of the source frames among stream entries ``[(id, fields), ...]``."""
    out = []
    for entry_id, fields in entries:
        event = orjson.loads(fields["e"])
        if event.get("type") == "frame" and event.get("stream") == "source":
            out.append((int(entry_id.split("-")[0]) / 1000, event))
    return out


def calls(client: redis.Redis) -> Counter[str]:
    """Calls so far per Redis command (INFO commandstats, script-issued calls included)."""
    stats = client.info("commandstats")
    return Counter({k.removeprefix("cmdstat_"): int(v["calls"]) for k, v in stats.items()})


def cpu_seconds(pids: list[int]) -> float:
    """CPU seconds (user + system) the processes have used so far."""
    total = 0.0
    for pid in pids:
        times = psutil.Process(pid).cpu_times()
        total += times.user + times.system
    return total


def sweep(fleet: Fleet, client: redis.Redis, plan: Plan) -> list[dict[str, Any]]:
    """Start r1, r2, r3 one after another; once the cameras are balanced over those running,
    count the frames they measure and the Redis commands over ``plan.window_s``."""
    rows = []
    for n, rid in enumerate(IDS, start=1):
        fleet.start(rid)
        until(lambda rid=rid: fleet.ready(rid), 180, f"{rid} ready")
        share = len(CAMERAS) // n

        def balanced(n: int = n, share: int = share) -> dict[str, str] | None:
            owners = measured_owners(fleet, "r1")
            if owners is None:
                return None
            counts = Counter(owners.values())
            return owners if all(counts[r] == share for r in IDS[:n]) else None

        until(balanced, plan.hold_off_s + 60, f"{len(CAMERAS)} cameras over {n} replica(s)")
        time.sleep(2.0)  # the moved cameras' sources open and reach their pace
        # nothing but the replicas talks to Redis in the window (no HTTP: it reads Redis)
        procs = [fleet.procs[r].pid for r in IDS[:n]]
        cpu0 = cpu_seconds(procs)
        before, t0 = calls(client), redis_now(client)
        time.sleep(plan.window_s)
        t1, after = redis_now(client), calls(client)
        cpu = cpu_seconds(procs) - cpu0
        per_command = after - before
        per_command.pop("info", None)
        per_command.pop("time", None)
        frames = frame_events(client, t0, t1)
        by_owner = Counter(str(e.get("owner")) for _, e in frames)
        span = t1 - t0
        rows.append({
            "replicas": n, "window_s": round(span, 1),
            "frames_per_s": len(frames) / span,
            "frames_per_s_by_replica": {r: by_owner[r] / span for r in IDS[:n]},
            "replica_cpu_s_per_s": cpu / span,
            "frames_per_cpu_s": len(frames) / cpu if cpu > 0 else 0.0,
            "redis_calls_per_s": {c: k / span for c, k in per_command.most_common()},
        })
    return rows


def kills(fleet: Fleet, client: redis.Redis, plan: Plan) -> list[dict[str, Any]]:
    """``kill -9`` the replica holding the most cameras, ``plan.kills`` times; each victim is
    started again at once and killed again once it holds cameras."""
    out = []
    for _ in range(plan.kills):
        def settled() -> tuple[str, dict[str, str]] | None:
            ready = [rid for rid in fleet.alive() if fleet.ready(rid)]
            if len(ready) < 2:
                return None
            owners = measured_owners(fleet, ready[0])
            if owners is None or not set(owners.values()) <= set(ready):
                return None
            return ready[0], owners

        _, owners = until(settled, plan.hold_off_s + 180, "two replicas up, every camera measured")
        counts = Counter(owners.values())
        victim = counts.most_common(1)[0][0]
        moved = sorted(c for c, o in owners.items() if o == victim)
        killed = fleet.kill(victim)
        last = f"{int(killed * 1000)}-0"
        first: dict[str, float] = {}
        deadline = time.monotonic() + plan.ttl_s + 60
        while set(first) < set(moved):
            if time.monotonic() > deadline:
                raise RuntimeError(f"{sorted(set(moved) - set(first))} not measured again "
                                   f"{plan.ttl_s + 60:g} s after kill -9 of {victim}")
            got: Any = client.xread({events_key(): last}, block=500)
            for _, entries in got or []:
                last = entries[-1][0]
                for at, event in _frames(entries):
                    camera = event.get("camera")
                    if camera in moved and event.get("owner") != victim:
                        first.setdefault(camera, at - killed)
        out.append({"victim": victim, "cameras": moved,
                    "handover_s": max(first.values()),
                    "by_camera_s": {c: round(s, 2) for c, s in sorted(first.items())}})
        fleet.start(victim)
    return out


def memory(client: redis.Redis, history: int) -> dict[str, Any]:
    """Bytes per camera by key (a list, the ended tracks, at its cap of ``history``
    entries), the fleet-wide keys, and bytes per event in the stream."""
    prefix = f"{DEFAULT_PREFIX}:"
    per_key: dict[str, list[float]] = {}
    at_cap: dict[str, list[float]] = {}
    shared: dict[str, int] = {}
    for key in client.scan_iter(match=f"{prefix}*", count=1000):
        size = int(client.memory_usage(key, samples=0) or 0)
        kind = client.type(key)
        camera = next((c for c in CAMERAS if key.endswith(f":{c}")), None)
        if camera is not None:
            pattern = key.removesuffix(camera) + "{camera}"
            per_key.setdefault(pattern, []).append(size)
            if kind == "list":
                # filled to the cap with entries of the mean size of those there now
                entries = client.lrange(key, 0, -1)
                mean = sum(len(e) for e in entries) / max(1, len(entries))
                at_cap.setdefault(pattern, []).append(size + (history - len(entries)) * mean)
            continue
        if kind == "hash":
            fields = client.hkeys(key)
            mine = [f for f in fields if f in CAMERAS]
            if mine:  # a hash with a field per camera: each camera's share
                pattern = f"{key} (a camera's field)"
                per_key.setdefault(pattern, []).extend([size / len(fields)] * len(mine))
                continue
        shared[key] = size
    n_events = int(client.xlen(events_key()))
    stream = shared.pop(events_key(), 0)
    now = {k: statistics.mean(v) for k, v in per_key.items()}
    full = {**now, **{k: statistics.mean(v) for k, v in at_cap.items()}}
    return {
        "per_camera_by_key": {k: int(v) for k, v in sorted(now.items())},
        "per_camera_at_history_cap_by_key": {k: int(v) for k, v in sorted(full.items())},
        "per_camera": int(sum(now.values())),
        "per_camera_at_history_cap": int(sum(full.values())),
        "history_cap": history,
        "fleet_wide": shared,
        "events": n_events,
        "per_event": stream / max(1, n_events),
    }


@dataclass(frozen=True)
class Traffic:
    """Redis commands per second, other than the events', as the sweep shows them paced:
    ``per_camera`` (renewals, source status), ``per_replica`` (its heartbeat, the holders'
    MGET) and ``per_pair`` (a heartbeat that looks at every member) -- fitted to the counts
    with 1, 2 and 3 replicas and the same cameras."""

    per_camera: float
    per_replica: float
    per_pair: float

    def calls_per_s(self, cameras: int, replicas: int) -> float:
        return (self.per_camera * cameras + self.per_replica * replicas
                + self.per_pair * replicas * replicas)


def fit_traffic(cameras: int, counts: dict[int, float]) -> Traffic:
    """The :class:`Traffic` through ``counts`` (replicas -> commands / s, same cameras);
    with fewer than three replica counts, no pair term; a term the noise makes negative
    is left out and the rest fitted again."""
    ns = sorted(counts)
    y = np.array([counts[n] for n in ns], np.float64)
    terms = [0, 1, 2][: min(3, len(ns))]
    while True:
        design = np.array([[float(cameras), n, n * n] for n in ns], np.float64)[:, terms]
        coef = np.linalg.lstsq(design, y, rcond=None)[0]
        negative = [t for t, c in zip(terms, coef, strict=True) if c < 0 and t != 0]
        if not negative:
            break
        terms.remove(negative[-1])
    full = dict.fromkeys((0, 1, 2), 0.0) | {t: float(c) for t, c in zip(terms, coef, strict=True)}
    return Traffic(per_camera=full[0], per_replica=full[1], per_pair=full[2])


def projection(traffic: Traffic, *, writes_per_frame: float, per_camera_bytes: float,
               per_event_bytes: float, fleet_wide_bytes: float, replicas: int,
               cameras: int = PROJECTED_CAMERAS, fps: float = PROJECTED_FPS,
               events_cap: int = EVENTS_CAP) -> dict[str, float]:
    """Redis load and memory for ``cameras`` measured at ``fps`` each on ``replicas``.
    Every replica reads the whole events stream; the stream is capped, so its memory does
    not grow with the cameras."""
    frames = cameras * fps
    leases = traffic.calls_per_s(cameras, replicas)
    writes = writes_per_frame * frames
    stream = per_event_bytes * events_cap
    return {
        "replicas": replicas, "frames_per_s": frames,
        "lease_status_calls_per_s": leases, "event_writes_per_s": writes,
        "calls_per_s": leases + writes,
        "event_reads_max_per_s": writes * replicas,
        "event_read_bytes_per_s": writes * replicas * per_event_bytes,
        "camera_bytes": per_camera_bytes * cameras, "stream_bytes": stream,
        "bytes": per_camera_bytes * cameras + stream + fleet_wide_bytes,
        "stream_holds_s": events_cap / writes if writes else math.inf,
    }


def run(plan: Plan) -> dict[str, Any]:
    load0 = os.getloadavg()[0]
    fleet = Fleet(Path(tempfile.mkdtemp(prefix="bench-fleet-")), plan.ttl_s)
    fleet.redis.start()
    client = redis.Redis.from_url(fleet.redis.url, decode_responses=True)
    try:
        rows = sweep(fleet, client, plan)
        mem = memory(client, int(Settings.model_fields["track_history"].default))
        handovers = kills(fleet, client, plan)
    finally:
        client.close()
        fleet.stop()
    return {"plan": plan.__dict__, "cameras": len(CAMERAS), "camera_fps": CAMERA_FPS,
            "sweep": rows, "memory": mem, "kills": handovers,
            "load_avg_1m": [load0, os.getloadavg()[0]]}


def _mib(n: float) -> str:
    return f"{n / 2**20:.1f} MiB" if n >= 2**20 else f"{n / 1024:.1f} KiB"


def report(got: dict[str, Any]) -> dict[str, Any]:
    """Print the tables; the summary figures (for the JSON)."""
    plan, rows, mem = got["plan"], got["sweep"], got["memory"]
    n_cams = got["cameras"]
    one = rows[0]["frames_per_s"]
    cores = os.cpu_count() or 1
    print_table(
        f"Frames measured / s, {n_cams} cameras asking {got['camera_fps']} fps each "
        f"({n_cams * got['camera_fps']} frames/s), lease TTL {plan['ttl_s']:g} s, each "
        f"replica MOHE_THREADS=1; {plan['window_s']:.1f} s windows",
        ["replicas", "cameras each", "frames / s", "per replica", "x 1 replica",
         "replica CPU s / s", "frames / CPU s", "Redis cmds / s"],
        [[r["replicas"], n_cams // r["replicas"], f"{r['frames_per_s']:.1f}",
          " ".join(f"{v:.1f}" for v in r["frames_per_s_by_replica"].values()),
          f"{r['frames_per_s'] / one:.2f}" if one else "-",
          f"{r['replica_cpu_s_per_s']:.2f}", f"{r['frames_per_cpu_s']:.1f}",
          f"{sum(r['redis_calls_per_s'].values()):.0f}"] for r in rows])
    print(f"  This machine has {cores} cores, shared with whatever else runs on it: a replica "
          "with one detector thread uses one core, so 2 replicas can fill both and a 3rd only "
          "shares them (no gain expected; what it costs is the fleet's overhead). A frame "
          "measured / s is a camera served at 1 fps. With a core per replica, each adds about "
          "its frames / CPU s. CPU s / s: what the replicas got of the "
          f"{cores} cores; frames / CPU s: what they measure with it, which the other "
          "load on the machine changes far less (the CPU includes decoding every frame of "
          "each clip, measured or not). "
          "Load average (1 min) "
          + " -> ".join(f"{x:.1f}" for x in got["load_avg_1m"]) + " from start to end.")

    kills = got["kills"]
    hand = [k["handover_s"] for k in kills]
    print_table(
        f"Handover after kill -9 (lease TTL {plan['ttl_s']:g} s): seconds from the kill until "
        "each of the victim's cameras has a frame measured by another replica",
        ["kill", "victim", "cameras", "handover s"],
        [[i, k["victim"], len(k["cameras"]), f"{k['handover_s']:.2f}"]
         for i, k in enumerate(kills, start=1)]
        + [["p50", "", "", f"{statistics.median(hand):.2f}"],
           ["max", "", "", f"{max(hand):.2f}"]])
    print(f"  A lease lapses at most TTL after its last renewal (renewed every "
          f"(TTL - 2) / 3 = {(plan['ttl_s'] - 2) / 3:.2f} s); the next round takes it, then "
          "the source opens and measures its first frame.")

    last = rows[-1]
    span_calls = last["redis_calls_per_s"]
    top = sorted(span_calls.items(), key=lambda kv: -kv[1])
    event_calls = sum(v for c, v in span_calls.items() if c in EVENT_COMMANDS)
    writes = span_calls.get("xadd", 0.0) / max(last["frames_per_s"], 1e-9)
    print_table(
        f"Redis commands, {last['replicas']} replicas, {n_cams} cameras, lease TTL "
        f"{plan['ttl_s']:g} s ({last['window_s']:.1f} s, INFO commandstats; calls from Lua "
        "scripts counted as the commands they are)",
        ["command", "calls / s", "/ camera / s"],
        [[c, f"{v:.1f}", f"{v / n_cams:.2f}"] for c, v in top if v >= 0.05]
        + [["all", f"{sum(span_calls.values()):.1f}",
            f"{sum(span_calls.values()) / n_cams:.2f}"],
           ["events (" + ", ".join(c for c in EVENT_COMMANDS if c in span_calls) + ")",
            f"{event_calls:.1f}", f"{event_calls / n_cams:.2f}"]])
    others = {r["replicas"]: sum(v for c, v in r["redis_calls_per_s"].items()
                                 if c not in EVENT_COMMANDS) for r in rows}
    traffic = fit_traffic(n_cams, others)
    print("  Leases, membership and source status (every command but the events'), "
          "commands / s with 1, 2, 3 replicas: "
          + ", ".join(f"{v:.1f}" for v in others.values())
          + f"; fitted: {traffic.per_camera:.2f} per camera (lease renewals, status) "
          f"+ {traffic.per_replica:.2f} per replica + {traffic.per_pair:.2f} per replica "
          "squared (each heartbeat reads every member). They are paced by the lease rounds "
          f"(every (TTL - 2) / 3 s) and status writes (every TTL / 3 s), not by the frames. "
          f"Events: {writes:.2f} XADD per frame measured (its summary, plus track events); "
          "every replica reads the stream (XREAD, a batch a call).")

    print_table(
        f"Redis memory per camera (MEMORY USAGE), ended tracks now and at their cap of "
        f"{mem['history_cap']} (MOHE_TRACK_HISTORY)",
        ["key", "now", f"at {mem['history_cap']} tracks"],
        [[k, f"{v} B", f"{mem['per_camera_at_history_cap_by_key'][k]} B"]
         for k, v in mem["per_camera_by_key"].items()]
        + [["per camera", _mib(mem["per_camera"]), _mib(mem["per_camera_at_history_cap"])],
           [f"one event in {events_key()}", f"{mem['per_event']:.0f} B", ""],
           ["fleet-wide keys", _mib(sum(mem["fleet_wide"].values())), ""]])

    frames = PROJECTED_CAMERAS * PROJECTED_FPS
    # a replica with a core of its own, at the best rate per CPU second measured here
    per_core = max(r["frames_per_cpu_s"] for r in rows)
    implied = max(1, math.ceil(frames / per_core)) if per_core > 0 else 0
    layouts = sorted({50, 100, 200, implied} - {0})
    projected = {r: projection(traffic, writes_per_frame=writes,
                               per_camera_bytes=mem["per_camera_at_history_cap"],
                               per_event_bytes=mem["per_event"],
                               fleet_wide_bytes=sum(mem["fleet_wide"].values()), replicas=r)
                 for r in layouts}
    print_table(
        f"Projection to {PROJECTED_CAMERAS:,} cameras measured at {PROJECTED_FPS:g} fps each "
        f"({frames:,.0f} frames / s), lease TTL {plan['ttl_s']:g} s, from the figures above "
        f"({implied} replicas: what {per_core:.1f} frames per CPU second, the best above, "
        "needs with a core each)",
        ["replicas", "cameras each", "leases+status cmds/s", "event writes/s",
         "all cmds/s", "XREAD out MiB/s", "Redis memory"],
        [[r, f"{PROJECTED_CAMERAS / r:.0f}", f"{p['lease_status_calls_per_s']:,.0f}",
          f"{p['event_writes_per_s']:,.0f}", f"{p['calls_per_s']:,.0f}",
          f"{p['event_read_bytes_per_s'] / 2**20:.1f}", _mib(p["bytes"])]
         for r, p in projected.items()])
    proj = projected[implied] if implied else next(iter(projected.values()))
    print(f"  Memory: {PROJECTED_CAMERAS:,} x {_mib(mem['per_camera_at_history_cap'])} "
          f"(track history full) + the events stream capped at {EVENTS_CAP:,} x "
          f"{mem['per_event']:.0f} B = {_mib(proj['stream_bytes'])} + fleet-wide keys; at "
          f"{proj['event_writes_per_s']:,.0f} events / s the cap holds the last "
          f"{proj['stream_holds_s']:.0f} s. Every replica reads every event (so /events on "
          "any replica carries every camera): the stream's bytes out of Redis grow with "
          "replicas x events; its XREAD calls are at most one per event per replica, fewer "
          "as each returns a batch. Calls inside Lua scripts (renewals, the heartbeat) are "
          "counted but cost no round trip.")
    return {
        "frames_per_s": {r["replicas"]: round(r["frames_per_s"], 2) for r in rows},
        "handover_p50_s": round(statistics.median(hand), 2),
        "handover_max_s": round(max(hand), 2),
        "traffic": {k: round(v, 3) for k, v in traffic.__dict__.items()},
        "xadd_per_frame": round(writes, 3),
        "redis_bytes_per_camera_at_history_cap": mem["per_camera_at_history_cap"],
        "redis_bytes_per_event": round(mem["per_event"], 1),
        "projection": {r: {k: round(v, 1) for k, v in p.items()} for r, p in projected.items()},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="lease TTL 3 s, 6 s windows, 2 kills (about 2 min)")
    args = parser.parse_args(argv)
    if shutil.which("redis-server") is None:
        print("bench_fleet: skipped, redis-server is not installed (apt-get install "
              "redis-server)")
        return 0
    got = run(QUICK if args.quick else FULL)
    summary = report(got)
    path = write_json("bench_fleet", {**got, "summary": summary})
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

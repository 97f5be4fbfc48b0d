"""A fleet on this machine: three `mohe serve` replicas, one redis-server, nginx in front.

    python -m bench.bench_fleet            # 5 kills
    python -m bench.bench_fleet --quick    # 2 kills

Measures, with the cameras pulling a looping 1280x720 clip at 1 fps and a lease TTL of 3 s:

* frames measured per second, summed over the replicas (the clip's fps bounds it: the
  aim is the fleet's overhead, not the detector's speed, which bench_service measures);
* handover after ``kill -9`` of the replica owning the most cameras: seconds until each of
  its cameras is measured by another replica (p50 and max over the kills);
* Redis commands per camera per second (lease renewals, heartbeats, status writes, events)
  and Redis memory per camera (its lease, epoch, status, profile, track history), plus
  one event in the capped stream; projected to 1,000 cameras.

Skips, saying so, without redis-server or nginx (the Debian packages).
"""

from __future__ import annotations

import argparse
import shutil
import signal
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import redis

from bench._common import REPO, print_table, write_json

sys.path[:0] = [str(REPO / "tests"), str(REPO / "tests" / "fleet")]


def _measured(fleet: Any, rid: str) -> int:
    import test_replicas as t

    return sum((c.get("source") or {}).get("frames_measured", 0)
               for c in t.cameras(fleet, rid).values())


def run(kills: int) -> dict[str, Any]:
    import test_replicas as t

    fleet = t.Fleet(Path(tempfile.mkdtemp(prefix="bench-fleet-")))
    fleet.redis.start()
    try:
        for rid in t.IDS:
            fleet.start(rid)
        for rid in t.IDS:
            fleet.wait_ready(rid)
        fleet.start_nginx()
        t.until(lambda: t.all_measured(fleet, "r1", t.CAMERAS), 60, "every camera measured")
        client = redis.Redis.from_url(fleet.redis.url, decode_responses=True)

        # throughput and Redis traffic over 10 s of steady state
        window = 10.0
        before = {rid: _measured(fleet, rid) for rid in t.IDS}
        ops0 = int(client.info("stats")["total_commands_processed"])
        calls0 = _calls(client)
        time.sleep(window)
        ops1 = int(client.info("stats")["total_commands_processed"])
        calls1 = _calls(client)
        by_command = sorted(((calls1[c] - calls0.get(c, 0)) / window, c) for c in calls1)[::-1]
        after = {rid: _measured(fleet, rid) for rid in t.IDS}
        # every replica's /cameras shows every camera (owner's status): count once, from r1
        measured_fps = (after["r1"] - before["r1"]) / window
        ops_per_camera = (ops1 - ops0) / window / len(t.CAMERAS)

        per_camera = []
        for camera in t.CAMERAS:
            keys = [f"mohe:lease:{camera}", f"mohe:epoch:{camera}", f"mohe:status:{camera}",
                    f"mohe:tracks:{camera}"]
            size = sum(int(client.memory_usage(k) or 0) for k in keys)
            size += len(client.hget("mohe:profiles", camera) or "") + len(camera) + 16
            per_camera.append(size)
        events = max(1, int(client.xlen("mohe:events")))
        per_event = int(client.memory_usage("mohe:events") or 0) / events

        handovers = []
        for _ in range(kills):
            owners = t.until(lambda: t.all_measured(fleet, "r1", t.CAMERAS), 60, "owned")
            victim = max(("r2", "r3"), key=lambda r: sum(o == r for o in owners.values()))
            fleet.procs[victim].send_signal(signal.SIGKILL)
            fleet.procs[victim].wait(timeout=10)
            killed = time.monotonic()

            def moved(victim: str = victim) -> bool:
                now = t.all_measured(fleet, "r1", t.CAMERAS)
                return bool(now) and victim not in now.values()

            t.until(moved, 60, "taken over")
            handovers.append(time.monotonic() - killed)
            fleet.start(victim)
            fleet.wait_ready(victim)
            time.sleep(8)  # the hold-off (2 x TTL): it takes its share back
        client.close()
    finally:
        fleet.stop()
    return {
        "cameras": len(t.CAMERAS), "replicas": len(t.IDS), "ttl_s": t.TTL_S,
        "measured_fps": round(measured_fps, 2),
        "redis_ops_per_camera_s": round(ops_per_camera, 1),
        "redis_bytes_per_camera": int(statistics.mean(per_camera)),
        "redis_bytes_per_event": int(per_event),
        "handover_s": [round(h, 2) for h in handovers],
        "redis_calls_per_s": {c: round(n, 1) for n, c in by_command[:8]},
    }


def _calls(client: redis.Redis) -> dict[str, int]:
    """Calls so far per Redis command (INFO commandstats)."""
    stats = client.info("commandstats")
    return {k.removeprefix("cmdstat_"): int(v["calls"]) for k, v in stats.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 kills instead of 5")
    args = parser.parse_args(argv)
    if shutil.which("redis-server") is None or (
            shutil.which("nginx") is None and not Path("/usr/sbin/nginx").exists()):
        print("bench_fleet: skipped, redis-server or nginx is not installed")
        return 0
    got = run(2 if args.quick else 5)
    hand = got["handover_s"]
    print_table(
        f"{got['replicas']} replicas on this machine (2 cores: they share them, so this shows "
        f"the fleet's overhead, not a scale-out), {got['cameras']} cameras at 1 fps, lease "
        f"TTL {got['ttl_s']} s", ["measure", "value"], [
        ["frames measured / s, all replicas", f"{got['measured_fps']:.2f}"],
        [f"handover after kill -9, p50 (n={len(hand)})", f"{statistics.median(hand):.2f} s"],
        ["handover after kill -9, max", f"{max(hand):.2f} s"],
        ["Redis commands / camera / s", f"{got['redis_ops_per_camera_s']:.1f}"],
        ["Redis memory / camera", f"{got['redis_bytes_per_camera'] / 1024:.1f} KiB"],
        ["Redis memory / event in the stream", f"{got['redis_bytes_per_event']} B"],
    ])
    print("Redis calls / s, all replicas: " + ", ".join(
        f"{c} {n:g}" for c, n in got["redis_calls_per_s"].items()))
    ops = got["redis_ops_per_camera_s"] * 1000
    mem = (got["redis_bytes_per_camera"] * 1000 + got["redis_bytes_per_event"] * 10_000)
    print(f"1,000 cameras: at most {ops:,.0f} Redis commands/s (an upper bound: the lease "
          f"rounds - heartbeat, renewal, holders - cost per replica and round, every "
          f"(TTL - 2) / 3 s, not per camera; events and status scale with cameras) and "
          f"{mem / 2**20:.0f} MiB (cameras plus the events stream capped at 10,000).")
    write_json("bench_fleet", got)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Soak: concurrent WS /stream clients, one of them a slow consumer.

    python -m bench.soak_streams            # 3 streams for 2 minutes
    python -m bench.soak_streams --quick    # 3 streams for 20 s

Each stream sends ``{"seq": n}`` and frame n (320x180 JPEG, one person, detector in native
input mode) at ``--fps`` on an absolute schedule. The last stream is the slow consumer: it
reads one result every ``--slow-read-s`` seconds with a small client-side queue, so its
results back up, first into the loopback socket buffers (kernel memory, megabytes), then
into the server's sends. A server that queued per stream would grow; this one must keep
its RSS flat, keep serving the other streams, and count every frame it drops.

Reported per stream: frames sent, results received, errors, the last ``dropped`` the server
sent; for the server: RSS once a second (warm = after the first tenth of the run), growth to
the end, ``mohe_frames_dropped_total`` and the active-stream gauge from /metrics.
Bars: RSS growth < ``--max-growth-mb`` (50); the fast streams answered for at least half
their frames; /metrics counts at least the drops the streams were told of; no stream left
open. The slow consumer's latency shows how stale its results get.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import re
import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import httpx
import numpy as np
import orjson
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

from bench._common import percentiles_ms, print_table, serve, write_json
from bench._frames import bench_profile, encode_jpeg, render_frame

SMALL_FRAME_PX = (320, 180)


@dataclass
class StreamLog:
    """What one client saw."""

    name: str
    sent: int = 0
    results: int = 0
    errors: int = 0
    last_dropped: int = 0
    latencies_s: list[float] = field(default_factory=list)
    closed: str | None = None


async def one_stream(
    url: str, jpeg: bytes, log: StreamLog, *, fps: float, seconds: float, read_delay_s: float
) -> None:
    """Produce for ``seconds`` at ``fps``; read results, sleeping ``read_delay_s`` after each."""
    sent_at: dict[int, float] = {}
    slow = read_delay_s > 0
    ws_url = url.replace("http://", "ws://", 1) + "/stream"
    # The slow consumer's own queue is kept small so backpressure reaches the server quickly.
    # No client keepalive: a stream that ends early is then the server's doing, not ours.
    async with connect(ws_url, max_size=None, max_queue=2 if slow else 64,
                       ping_interval=None) as ws:

        async def receive() -> None:
            async for message in ws:
                body = orjson.loads(message)
                if "error" in body:
                    log.errors += 1
                else:
                    log.results += 1
                    log.latencies_s.append(time.perf_counter() - sent_at[body["seq"]])
                log.last_dropped = body["dropped"]
                if slow:
                    await asyncio.sleep(read_delay_s)

        receiver = asyncio.create_task(receive())
        start = time.perf_counter()
        try:
            for n in range(int(seconds * fps)):
                wait = start + n / fps - time.perf_counter()
                if wait > 0:
                    await asyncio.sleep(wait)
                sent_at[n] = time.perf_counter()
                await ws.send(orjson.dumps({"seq": n}).decode())
                await ws.send(jpeg)
                log.sent += 1
            await asyncio.sleep(2.0)  # the frame in progress (and one waiting) still answer
        except ConnectionClosed as exc:
            log.closed = f"{exc.rcvd.code if exc.rcvd else 'no close frame'}"
        finally:
            receiver.cancel()
            with contextlib.suppress(asyncio.CancelledError, ConnectionClosed):
                await receiver


def _metric(text: str, pattern: str) -> float:
    return sum(float(m) for m in re.findall(pattern, text, re.M))


async def soak(
    url: str, jpeg: bytes, *, streams: int, fps: float, seconds: float, slow_read_s: float,
    rss_mib: Any,
) -> tuple[list[StreamLog], list[tuple[float, float]], float]:
    """Run the streams; their logs, the RSS series (t_s, MiB) and the peak active streams."""
    logs = [StreamLog(f"fast {i + 1}") for i in range(streams - 1)] + [StreamLog("slow")]
    tasks = [
        asyncio.create_task(one_stream(
            url, jpeg, log, fps=fps, seconds=seconds,
            read_delay_s=slow_read_s if log.name == "slow" else 0.0,
        ))
        for log in logs
    ]
    rss: list[tuple[float, float]] = []
    active_peak = 0.0
    start = time.perf_counter()
    async with httpx.AsyncClient(base_url=url, timeout=10) as http:
        while not all(t.done() for t in tasks):
            rss.append((time.perf_counter() - start, rss_mib()))
            text = (await http.get("/metrics")).text
            active_peak = max(active_peak, _metric(text, r"^mohe_active_streams (\S+)"))
            await asyncio.sleep(1.0)
    for t in tasks:
        await t  # re-raise a client failure
    rss.append((time.perf_counter() - start, rss_mib()))
    return logs, rss, active_peak


def main(argv: list[str] | None = None) -> int:
    """Run the soak; returns 0 when memory stayed bounded and the slow stream's drops counted."""
    parser = argparse.ArgumentParser(prog="python -m bench.soak_streams",
                                     description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--quick", action="store_true", help="20 s instead of 2 minutes")
    parser.add_argument("--seconds", type=float, default=None, help="stream length (120)")
    parser.add_argument("--streams", type=int, default=3)
    parser.add_argument("--fps", type=float, default=10.0, help="frames/s each stream sends")
    parser.add_argument("--slow-read-s", type=float, default=0.5,
                        help="the slow consumer's pause after each result")
    parser.add_argument("--max-growth-mb", type=float, default=50.0)
    args = parser.parse_args(argv)
    seconds = args.seconds or (20.0 if args.quick else 120.0)

    profile = bench_profile()
    small = cv2.resize(render_frame(profile), SMALL_FRAME_PX, interpolation=cv2.INTER_AREA)
    jpeg = encode_jpeg(np.ascontiguousarray(small, dtype=np.uint8))
    with serve(profile, threads=None, workers=None, input_mode="native") as server:
        logs, rss, active_peak = asyncio.run(soak(
            server.url, jpeg, streams=args.streams, fps=args.fps, seconds=seconds,
            slow_read_s=args.slow_read_s, rss_mib=server.rss.now_mib,
        ))
        time.sleep(1.0)  # let the server finish closing the streams
        text = httpx.get(server.url + "/metrics", timeout=10).text
    dropped_total = _metric(text, r"^mohe_frames_dropped_total\{[^}]*\} (\S+)")
    active_after = _metric(text, r"^mohe_active_streams (\S+)")

    rows = []
    for log in logs:
        lat = percentiles_ms(log.latencies_s, (50, 99))
        rows.append([log.name, log.sent, log.results, log.errors, log.last_dropped,
                     log.results / max(log.sent, 1) * 100, lat["p50"], lat["p99"],
                     log.closed or "-"])
    print_table(
        f"{args.streams} streams x {args.fps:g} fps for {seconds:g} s, 320x180 JPEG; "
        f"slow consumer reads one result every {args.slow_read_s:g} s",
        ["stream", "sent", "results", "errors", "dropped", "answered %", "p50 ms", "p99 ms",
         "closed"],
        rows,
    )
    warm = next((mib for t, mib in rss if t >= seconds / 10), rss[-1][1])
    growth = rss[-1][1] - warm
    peak = max(mib for _, mib in rss)
    print_table(
        "Server", ["RSS start MiB", "RSS warm MiB", "RSS peak MiB", "RSS end MiB", "growth MiB",
                   "dropped (metrics)", "active streams peak", "active after"],
        [[rss[0][1], warm, peak, rss[-1][1], growth, int(dropped_total), int(active_peak),
          int(active_after)]],
    )
    slow = logs[-1]
    fast_answered = min((log.results / max(log.sent, 1) for log in logs[:-1]), default=1.0)
    ok = (growth < args.max_growth_mb and fast_answered >= 0.5 and active_after == 0
          and dropped_total >= sum(log.last_dropped for log in logs))
    path = write_json("soak_streams-quick" if args.quick else "soak_streams", {
        "args": vars(args), "seconds": seconds,
        "streams": [{"name": s.name, "sent": s.sent, "results": s.results, "errors": s.errors,
                     "dropped_reported": s.last_dropped, "closed": s.closed,
                     "latency_ms": percentiles_ms(s.latencies_s, (50, 99))} for s in logs],
        "server": {"rss_series": rss, "rss_warm_mib": warm, "rss_peak_mib": peak,
                   "rss_growth_mib": growth, "dropped_total": dropped_total,
                   "active_streams_peak": active_peak, "active_after": active_after},
        "passed": ok,
    })
    slow_p99 = percentiles_ms(slow.latencies_s, (99,))["p99"]
    print(f"\n{'PASS' if ok else 'FAIL'}: RSS growth {growth:.1f} MiB (bar < "
          f"{args.max_growth_mb:.0f}), fast streams answered >= {fast_answered:.1%}, "
          f"{int(dropped_total)} drops counted, {int(active_after)} streams left open; "
          f"the slow consumer's results were up to {slow_p99 / 1e3:.1f} s stale; wrote {path}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())

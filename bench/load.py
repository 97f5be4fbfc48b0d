"""Load on a real server over loopback: concurrency, then memory over many requests.

    python -m bench.load            # 8 clients for 60 s, then 10,000 requests (~5 min)
    python -m bench.load --quick    # 8 clients for 10 s, then 1,000 requests

Phase 1, concurrency: ``--clients`` threads, each with its own keep-alive connection, post a
small frame (320x180, the bench camera's aspect, one person; the detector in native input
mode) to ``/estimate`` for
``--duration`` seconds; zero 5xx is the bar, latency p50/p90/p99 and throughput are reported.

Phase 2, memory: ``--requests`` requests by the same clients, one in ten of them hostile (not an
image, truncated JPEG, bad JSON, unknown camera, a PNG decompression bomb) so the error paths
are in the loop too; the server's RSS is read before and after (psutil). The bar: zero 5xx and
RSS growth under ``--max-growth-mb`` (50 MB). Exit status 1 when a bar is missed.
"""

from __future__ import annotations

import argparse
import itertools
import struct
import threading
import time
import zlib
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import httpx
import numpy as np

from bench._common import percentiles_ms, print_table, serve, write_json
from bench._frames import bench_profile, encode_jpeg, render_frame

SMALL_FRAME_PX = (320, 180)


@dataclass(frozen=True)
class Request:
    """One request the clients send: what, and whether it is a hostile one."""

    name: str
    path: str
    content: bytes
    content_type: str
    hostile: bool


def _png_bomb(width: int, height: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    crc = zlib.crc32(b"IHDR" + ihdr) & 0xFFFFFFFF
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + ihdr + struct.pack(">I", crc)


def requests_for(frame_jpeg: bytes) -> tuple[Request, list[Request]]:
    """The valid request and the hostile ones mixed into phase 2."""
    valid = Request("valid", "/estimate", frame_jpeg, "image/jpeg", hostile=False)
    hostile = [
        Request("not an image", "/estimate", b"definitely not a picture", "image/jpeg", True),
        Request("truncated jpeg", "/estimate", frame_jpeg[: len(frame_jpeg) // 2], "image/jpeg",
                True),
        Request("bad json", "/estimate", b'{"image": ', "application/json", True),
        Request("unknown camera", "/estimate?camera=nope", frame_jpeg, "image/jpeg", True),
        Request("png bomb", "/estimate", _png_bomb(100_000, 100_000), "image/png", True),
    ]
    return valid, hostile


@dataclass
class Tally:
    """What the clients saw, shared between their threads (appends are atomic in CPython)."""

    latencies_s: list[float] = field(default_factory=list)
    statuses: Counter[int] = field(default_factory=Counter)
    transport_errors: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def record(self, request: Request, status: int | None, elapsed_s: float) -> None:
        with self.lock:
            if status is None:
                self.transport_errors += 1
                return
            self.statuses[status] += 1
            if not request.hostile and status == 200:
                self.latencies_s.append(elapsed_s)

    @property
    def server_errors(self) -> int:
        return sum(n for status, n in self.statuses.items() if status >= 500)


def run_clients(url: str, clients: int, next_request: Callable[[], Request | None]) -> Tally:
    """``clients`` threads posting what ``next_request`` hands out until it returns None."""
    tally = Tally()

    def client() -> None:
        with httpx.Client(base_url=url, timeout=60.0) as http:
            while (request := next_request()) is not None:
                start = time.perf_counter()
                try:
                    r = http.post(request.path, content=request.content,
                                  headers={"Content-Type": request.content_type})
                    status: int | None = r.status_code
                except httpx.TransportError:
                    status = None
                tally.record(request, status, time.perf_counter() - start)

    threads = [threading.Thread(target=client, daemon=True) for _ in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return tally


def main(argv: list[str] | None = None) -> int:
    """Run both phases; returns 0 when every bar is met."""
    parser = argparse.ArgumentParser(prog="python -m bench.load",
                                     description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--quick", action="store_true", help="10 s and 1,000 requests")
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--duration", type=float, default=None, help="phase 1 seconds (60)")
    parser.add_argument("--requests", type=int, default=None, help="phase 2 requests (10000)")
    parser.add_argument("--max-growth-mb", type=float, default=50.0)
    args = parser.parse_args(argv)
    duration_s = args.duration or (10.0 if args.quick else 60.0)
    total = args.requests or (1_000 if args.quick else 10_000)

    profile = bench_profile()
    small = cv2.resize(render_frame(profile), SMALL_FRAME_PX, interpolation=cv2.INTER_AREA)
    valid, hostile = requests_for(encode_jpeg(np.ascontiguousarray(small, dtype=np.uint8)))

    # Native input mode: the small frame is run at its own size, so 10,000 requests take
    # minutes, not the quarter hour a 416 px letterbox would on two shared cores.
    with serve(profile, threads=None, workers=None, input_mode="native") as server:
        # Phase 1: valid frames only, until the deadline.
        deadline = time.monotonic() + duration_s

        def until_deadline() -> Request | None:
            return valid if time.monotonic() < deadline else None

        start = time.perf_counter()
        load = run_clients(server.url, args.clients, until_deadline)
        load_s = time.perf_counter() - start

        # Phase 2: a fixed number of requests, one in ten hostile.
        rss_before = server.rss.now_mib()
        server.rss.reset_peak()
        mix = itertools.cycle([valid] * 9 + [None])  # None: the next hostile one
        bad = itertools.cycle(hostile)
        handed = itertools.count()
        lock = threading.Lock()

        def fixed_count() -> Request | None:
            with lock:
                if next(handed) >= total:
                    return None
                return next(mix) or next(bad)

        start = time.perf_counter()
        soak = run_clients(server.url, args.clients, fixed_count)
        soak_s = time.perf_counter() - start
        rss_after = server.rss.now_mib()
        rss_peak = server.rss.peak_mib

    done = sum(load.statuses.values())
    lat = percentiles_ms(load.latencies_s)
    print_table(
        f"Phase 1: {args.clients} clients for {duration_s:.0f} s, POST /estimate "
        f"{SMALL_FRAME_PX[0]}x{SMALL_FRAME_PX[1]} JPEG ({len(valid.content)} B)",
        ["requests", "req/s", "p50 ms", "p90 ms", "p99 ms", "5xx", "transport errors"],
        [[done, done / load_s, lat["p50"], lat["p90"], lat["p99"], load.server_errors,
          load.transport_errors]],
    )
    growth = rss_after - rss_before
    print_table(
        f"Phase 2: {total} requests ({len(hostile)} hostile kinds, 1 in 10), server RSS",
        ["requests", "req/s", "statuses", "5xx", "RSS before MiB", "RSS after MiB",
         "peak MiB", "growth MiB"],
        [[sum(soak.statuses.values()), total / soak_s,
          " ".join(f"{s}:{n}" for s, n in sorted(soak.statuses.items())),
          soak.server_errors, rss_before, rss_after, rss_peak, growth]],
    )
    ok = (load.server_errors == soak.server_errors == 0 and growth < args.max_growth_mb
          and load.transport_errors == soak.transport_errors == 0)
    path = write_json("load-quick" if args.quick else "load", {
        "clients": args.clients,
        "frame_px": list(SMALL_FRAME_PX),
        "phase1": {"duration_s": duration_s, "requests": done, "req_per_s": done / load_s,
                   "latency_ms": lat, "statuses": dict(load.statuses),
                   "transport_errors": load.transport_errors},
        "phase2": {"requests": total, "req_per_s": total / soak_s,
                   "statuses": dict(soak.statuses), "transport_errors": soak.transport_errors,
                   "rss_before_mib": rss_before, "rss_after_mib": rss_after,
                   "rss_peak_mib": rss_peak, "rss_growth_mib": growth,
                   "max_growth_mb": args.max_growth_mb},
        "passed": ok,
    })
    print(f"\n{'PASS' if ok else 'FAIL'}: zero 5xx and RSS growth {growth:.1f} MiB "
          f"(bar < {args.max_growth_mb:.0f}); wrote {path}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())

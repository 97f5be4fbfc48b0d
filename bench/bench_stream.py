"""WS /stream under a 20 fps camera: processed fps, drops, latency, and the server's memory.

    python -m bench.bench_stream            # 5 minutes at 20 fps, input_mode fixed
    python -m bench.bench_stream --quick    # 30 seconds

A producer sends ``{"seq": n}`` and then frame n (the same 1280x720 JPEG) every 1/fps s on
an absolute schedule; a receiver matches each result to its send time by ``seq``. The server
runs as a subprocess (``python -m app serve``); its RSS is sampled once a second.

Targets: latency p95 <= 2x one frame's processing time (the median of the
results' ``timings_ms.total``): latest-frame-wins means a frame waits for at most the one in
progress, never a queue; RSS growth < 20 MB between the end of the first tenth of the run
(allocator and caches warmed) and the end.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import time
from typing import Any

import orjson
from websockets.asyncio.client import connect

from app.core.choices import INPUT_MODES
from bench._common import percentiles_ms, print_table, serve, write_json
from bench._frames import bench_profile, encode_jpeg, render_frame

_MIB = 1024 * 1024


async def produce_and_receive(
    url: str, jpeg: bytes, *, fps: float, seconds: float, input_mode: str,
    rss_mib: Any,
) -> dict[str, Any]:
    """Stream for ``seconds``; the raw per-frame records and the RSS series (t_s, MiB)."""
    sent_at: dict[int, float] = {}
    results: list[dict[str, Any]] = []
    rss: list[tuple[float, float]] = []
    ws_url = url.replace("http://", "ws://", 1) + "/stream"
    async with connect(ws_url, max_size=None) as ws:
        await ws.send(orjson.dumps({"input_mode": input_mode}).decode())

        async def receive() -> None:
            async for message in ws:
                now = time.perf_counter()
                body = orjson.loads(message)
                body["latency_s"] = now - sent_at[body["seq"]]
                results.append(body)

        receiver = asyncio.create_task(receive())
        start = time.perf_counter()
        total = int(seconds * fps)
        late = 0
        for n in range(total):
            due = start + n / fps
            wait = due - time.perf_counter()
            if wait > 0:
                await asyncio.sleep(wait)
            elif wait < -1.0 / fps:
                late += 1  # the producer itself fell a frame behind (client-side CPU)
            sent_at[n] = time.perf_counter()
            await ws.send(orjson.dumps({"seq": n}).decode())
            await ws.send(jpeg)
            if n % int(fps) == 0:
                rss.append((sent_at[n] - start, rss_mib()))
        send_s = time.perf_counter() - start
        # The frame in progress (and at most one waiting) still answers; then stop.
        await asyncio.sleep(2.0)
        receiver.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await receiver
        rss.append((time.perf_counter() - start, rss_mib()))
    return {"sent": total, "send_s": send_s, "late_sends": late, "results": results,
            "rss": rss}


def summarise(raw: dict[str, Any], seconds: float) -> dict[str, Any]:
    """Processed fps, drops, latency percentiles, processing time and RSS growth."""
    ok = [r for r in raw["results"] if "error" not in r]
    latencies = [r["latency_s"] for r in ok]
    processing = percentiles_ms([r["timings_ms"]["total"] / 1e3 for r in ok], (50, 95))
    processing_ms = processing["p50"]
    rss = raw["rss"]
    warm = [mib for t, mib in rss if t >= seconds / 10] or [rss[-1][1]]
    lat = percentiles_ms(latencies, (50, 95, 99))
    return {
        "sent": raw["sent"],
        "processed": len(ok),
        "errors": len(raw["results"]) - len(ok),
        "dropped_reported": max((r["dropped"] for r in raw["results"]), default=0),
        "unanswered": raw["sent"] - len(raw["results"]),
        "late_sends": raw["late_sends"],
        "processed_fps": len(ok) / raw["send_s"],
        **lat,
        "processing_ms_p50": processing_ms,
        "processing_ms_p95": processing["p95"],
        "p95_over_processing": lat["p95"] / processing_ms,
        "rss_start_mib": rss[0][1],
        "rss_warm_mib": warm[0],
        "rss_end_mib": rss[-1][1],
        "rss_max_mib": max(mib for _, mib in rss),
        "rss_growth_mib": rss[-1][1] - warm[0],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_stream", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="30 s instead of 5 min")
    parser.add_argument("--seconds", type=float, default=None,
                        help="stream length (default 300; --quick 30)")
    parser.add_argument("--fps", type=float, default=20.0, help="producer rate (default 20)")
    parser.add_argument("--input-mode", default="fixed", choices=INPUT_MODES,
                        help="detector input mode of the stream (default fixed: real time)")
    parser.add_argument("--threads", type=int, default=None, help="MOHE_THREADS (default unset)")
    parser.add_argument("--workers", type=int, default=None,
                        help="MOHE_INFERENCE_WORKERS (default unset: the service default)")
    args = parser.parse_args(argv)
    seconds = args.seconds or (30.0 if args.quick else 300.0)
    jpeg = encode_jpeg(render_frame(bench_profile()))
    with serve(bench_profile(), threads=args.threads, workers=args.workers) as server:
        raw = asyncio.run(produce_and_receive(
            server.url, jpeg, fps=args.fps, seconds=seconds, input_mode=args.input_mode,
            rss_mib=server.rss.now_mib,
        ))
    s = summarise(raw, seconds)
    print_table(
        f"/stream, 1280x720 JPEG at {args.fps:g} fps for {seconds:g} s, input_mode="
        f"{args.input_mode}, threads {args.threads or 'ORT default'}, "
        f"workers {args.workers or 'default'}",
        ["sent", "processed", "fps", "dropped", "errors", "p50 ms", "p95 ms", "p99 ms",
         "frame ms", "frame p95", "p95/frame", "RSS warm MiB", "RSS end MiB", "growth MiB"],
        [[s["sent"], s["processed"], s["processed_fps"], s["dropped_reported"], s["errors"],
          s["p50"], s["p95"], s["p99"], s["processing_ms_p50"], s["processing_ms_p95"],
          s["p95_over_processing"],
          s["rss_warm_mib"], s["rss_end_mib"], s["rss_growth_mib"]]],
    )
    print(f"  targets: p95 <= 2x frame time: {s['p95_over_processing']:.2f}x "
          f"({'met' if s['p95_over_processing'] <= 2 else 'NOT met'}); RSS growth "
          f"{s['rss_growth_mib']:.1f} MiB < 20 MB "
          f"({'met' if s['rss_growth_mib'] * _MIB < 20e6 else 'NOT met'}); "
          f"{s['unanswered']} frames unanswered (dropped or in flight at the end), "
          f"{s['late_sends']} sends late on the client side")
    path = write_json("bench_stream", {"args": vars(args), "seconds": seconds, "summary": s,
                                       "rss_series": raw["rss"]})
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

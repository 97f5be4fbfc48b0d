"""/estimate end to end on a real server over loopback, against the bare ONNX session.

    python -m bench.bench_service            # fixed + tiles, 1/2/4/8 clients, thread sweep
    python -m bench.bench_service --quick    # fixed only, 1 and 4 clients, no sweep

For each server configuration (ORT intra-op threads x inference workers) it measures, in the
same run and with the same thread settings:

- the bare floor: a plain ``onnxruntime.InferenceSession`` running the input tensor the mode
  builds (fixed (1, 3, 416, 416); tiles (T, 3, 416, 416)), sequentially (ms per frame) and
  with ``workers`` threads at once (frames/s), plus ``Detector.detect`` (pre + run + post);
- the service: ``python -m app serve`` as a subprocess, N asyncio httpx clients posting the
  same 1280x720 JPEG for a fixed time; latency p50/p90/p99, throughput, the response's
  ``timings_ms.inference``, the server's RSS idle and at its peak under load.

Service overhead = (end-to-end p50 - bare session.run) / end-to-end p50 at one client;
throughput share = service frames/s at 4 clients / bare session frames/s. Targets:
overhead <= 10 %, share >= 90 %. The machine is shared: compare within one run only.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import threading
import time
from contextlib import ExitStack
from dataclasses import dataclass
from typing import Any

import httpx
import numpy as np
import numpy.typing as npt

from app.detection.detector import Detector
from app.detection.tiling import tile_grid, tile_side_px
from bench._common import MODEL, percentiles_ms, print_table, serve, write_json
from bench._frames import bench_profile, encode_jpeg, render_frame

_MODEL_PX = 416  # NanoDet-m's own size: the fixed-mode input and the tile size


def input_shape(mode: str, width: int, height: int) -> tuple[int, int, int, int]:
    """The (B, 3, H, W) tensor the detector runs for a width x height frame in ``mode``:
    fixed one model-size square; tiles the grid plus the whole-frame pass the detector adds
    when the grid has more than one row; native the frame rounded up to the stride 32."""
    if mode == "fixed":
        return (1, 3, _MODEL_PX, _MODEL_PX)
    if mode == "native":
        return (1, 3, -(-height // 32) * 32, -(-width // 32) * 32)
    grid = tile_grid(width, height, tile_side_px(width, height, _MODEL_PX))
    return (len(grid) + int(grid.interior[:, 1].any()), 3, _MODEL_PX, _MODEL_PX)


class BareSession:
    """A plain ``onnxruntime.InferenceSession`` of the model running one fixed tensor."""

    def __init__(self, session: Any, tensor: npt.NDArray[np.float32]) -> None:
        self._session = session
        self._feed = {session.get_inputs()[0].name: tensor}
        for _ in range(2):
            self.run()

    def run(self) -> None:
        self._session.run(None, self._feed)

    def measure(self, workers: int, seconds: float) -> dict[str, float]:
        """session.run alone: median ms one call at a time for half of ``seconds``, then
        runs/s with ``workers`` threads calling at once for the other half."""
        times: list[float] = []
        deadline = time.perf_counter() + seconds / 2
        while time.perf_counter() < deadline or len(times) < 3:
            t0 = time.perf_counter()
            self.run()
            times.append(time.perf_counter() - t0)
        done = [0] * workers

        def loop(k: int, until: float) -> None:
            while time.perf_counter() < until or done[k] == 0:
                self.run()
                done[k] += 1

        start = time.perf_counter()
        pool = [threading.Thread(target=loop, args=(k, start + seconds / 2))
                for k in range(workers)]
        for t in pool:
            t.start()
        for t in pool:
            t.join()
        wall = time.perf_counter() - start
        return {"session_ms": statistics.median(times) * 1e3, "session_fps": sum(done) / wall}


def bare_session(threads: int | None, shape: tuple[int, int, int, int]) -> BareSession:
    """A session with the service's thread setting and a random tensor of ``shape``."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    if threads is not None:
        options.intra_op_num_threads = threads
    session = ort.InferenceSession(str(MODEL), options, providers=["CPUExecutionProvider"])
    return BareSession(session, np.random.default_rng(0).normal(size=shape).astype(np.float32))


def bare_detector(
    frame: npt.NDArray[np.uint8], mode: str, *, threads: int | None, runs: int
) -> dict[str, float]:
    """Detector.detect on the decoded frame: median total ms and its stages."""
    detector = Detector.from_path(MODEL, intra_op_threads=threads)
    detector.detect(frame, input_mode=mode)
    totals, stages = [], []
    for _ in range(runs):
        t0 = time.perf_counter()
        out = detector.detect(frame, input_mode=mode)
        totals.append(time.perf_counter() - t0)
        stages.append(out.timings_ms)
    result = {"detect_ms": statistics.median(totals) * 1e3}
    for key in ("preprocess", "inference", "postprocess"):
        result[f"detect_{key}_ms"] = statistics.median(s[key] for s in stages)
    return result


@dataclass
class Level:
    """One load level's raw samples."""

    clients: int
    latencies_s: list[float]
    inference_ms: list[float]
    wall_s: float

    def summary(self) -> dict[str, Any]:
        # What the service adds over the detector's own time, as a share of that time.
        share = [
            (lat * 1e3 - inf) / inf
            for lat, inf in zip(self.latencies_s, self.inference_ms, strict=True)
        ]
        return {
            "clients": self.clients,
            "requests": len(self.latencies_s),
            "fps": len(self.latencies_s) / self.wall_s,
            **percentiles_ms(self.latencies_s),
            "inference_ms_p50": statistics.median(self.inference_ms),
            "overhead_vs_response_inference": statistics.median(share),
        }


async def load(url: str, jpeg: bytes, mode: str, clients: int, seconds: float) -> Level:
    """``clients`` concurrent posters for ``seconds`` after one warm-up request each."""
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    headers = {"Content-Type": "image/jpeg"}
    params = {"input_mode": mode}
    latencies: list[float] = []
    inference: list[float] = []
    async with httpx.AsyncClient(base_url=url, limits=limits, timeout=60.0) as http:

        async def post() -> tuple[float, float]:
            t0 = time.perf_counter()
            response = await http.post("/estimate", content=jpeg, headers=headers, params=params)
            elapsed = time.perf_counter() - t0
            response.raise_for_status()
            return elapsed, float(response.json()["timings_ms"]["inference"])

        await asyncio.gather(*(post() for _ in range(clients)))
        start = time.perf_counter()
        until = start + seconds

        async def client() -> None:
            while time.perf_counter() < until:
                elapsed, inf = await post()
                latencies.append(elapsed)
                inference.append(inf)

        await asyncio.gather(*(client() for _ in range(clients)))
        wall = time.perf_counter() - start
    return Level(clients, latencies, inference, wall)


def run_config(
    *, threads: int | None, workers: int, plan: dict[str, list[int]], rounds: int,
    seconds: float, frame: npt.NDArray[np.uint8], jpeg: bytes,
) -> dict[str, Any]:
    """Bare floor and server under load for one threads x workers setting, interleaved.

    For every (mode, clients) level, ``rounds`` times: the bare session for ``seconds / 2``,
    then the server for ``seconds``; ratios are taken per round (the two halves seconds
    apart, so a neighbour's load burst hits both) and their median is reported.
    """
    height, width = frame.shape[:2]
    bare: dict[str, dict[str, float]] = {}
    levels: dict[str, list[dict[str, Any]]] = {}
    with serve(bench_profile(), threads=threads, workers=workers) as server:
        idle_mib = server.rss.now_mib()
        server.rss.reset_peak()
        for mode, clients in plan.items():
            shape = input_shape(mode, width, height)
            bare[mode] = bare_detector(frame, mode, threads=threads,
                                       runs=6 if mode == "tiles" else 20)
            session = bare_session(threads, shape)
            levels[mode] = []
            for n in clients:
                floors, runs = [], []
                for _ in range(rounds):
                    floors.append(session.measure(workers, seconds / 2))
                    runs.append(asyncio.run(load(server.url, jpeg, mode, n, seconds)))
                levels[mode].append(combine(runs, floors))
            bare[mode]["session_ms"] = statistics.median(
                f["session_ms"] for lv in levels[mode] for f in lv["floors"])
            bare[mode]["session_fps"] = statistics.median(
                f["session_fps"] for lv in levels[mode] for f in lv["floors"])
        peak_mib = server.rss.peak_mib
    return {
        "threads": threads, "workers": workers, "bare": bare, "levels": levels,
        "rss_idle_mib": idle_mib, "rss_peak_mib": peak_mib,
    }


def combine(runs: list[Level], floors: list[dict[str, float]]) -> dict[str, Any]:
    """One level's rounds: pooled latency stats, and per-round ratios to the bare floor."""
    pooled = Level(
        runs[0].clients,
        [x for r in runs for x in r.latencies_s],
        [x for r in runs for x in r.inference_ms],
        sum(r.wall_s for r in runs),
    ).summary()
    per_round = [(r.summary(), f) for r, f in zip(runs, floors, strict=True)]
    pooled["overhead"] = statistics.median(
        (s["p50"] - f["session_ms"]) / s["p50"] for s, f in per_round)
    pooled["share"] = statistics.median(s["fps"] / f["session_fps"] for s, f in per_round)
    pooled["floors"] = floors
    return pooled


def targets(config: dict[str, Any], mode: str) -> dict[str, float]:
    """Overhead at 1 client and throughput share at 4 clients (NaN where not measured)."""
    by_clients = {lv["clients"]: lv for lv in config["levels"][mode]}
    one, four = by_clients.get(1), by_clients.get(4)
    return {
        "overhead_1": one["overhead"] if one else float("nan"),
        "overhead_resp_1": one["overhead_vs_response_inference"] if one else float("nan"),
        "share_4": four["share"] if four else float("nan"),
    }


def _label(threads: int | None) -> str:
    return "ORT default" if threads is None else str(threads)


def report(config: dict[str, Any]) -> None:
    """The per-mode tables of one configuration."""
    t, w = _label(config["threads"]), config["workers"]
    for mode, levels in config["levels"].items():
        bare = config["bare"][mode]
        print_table(
            f"/estimate, 1280x720 JPEG, input_mode={mode}, intra-op threads {t}, workers {w}"
            f" | bare session.run {bare['session_ms']:.1f} ms, {bare['session_fps']:.1f} fps"
            f" ({w} caller(s)); Detector.detect {bare['detect_ms']:.1f} ms"
            f" (pre {bare['detect_preprocess_ms']:.1f}, run {bare['detect_inference_ms']:.1f},"
            f" post {bare['detect_postprocess_ms']:.1f})",
            ["clients", "requests", "p50 ms", "p90 ms", "p99 ms", "fps", "resp inf ms",
             "overhead %", "fps / bare %"],
            [
                [lv["clients"], lv["requests"], lv["p50"], lv["p90"], lv["p99"], lv["fps"],
                 lv["inference_ms_p50"], 100 * lv["overhead"], 100 * lv["share"]]
                for lv in levels
            ],
        )
        got = targets(config, mode)
        print(
            f"  overhead at 1 client {100 * got['overhead_1']:.1f} % vs bare session.run"
            f" ({100 * got['overhead_resp_1']:.1f} % vs the response's own inference time),"
            f" target <= 10 %; fps at 4 clients {100 * got['share_4']:.1f} % of bare,"
            " target >= 90 %"
        )
    print(f"  server RSS: idle {config['rss_idle_mib']:.1f} MiB, peak under load "
          f"{config['rss_peak_mib']:.1f} MiB")


def sweep(
    *, rounds: int, seconds: float, frame: npt.NDArray[np.uint8], jpeg: bytes
) -> list[dict[str, Any]]:
    """Threads (1, 2) x workers (1, 2) in fixed mode, all four servers up at once and
    measured round-robin (1 and 4 clients each, plus the bare session), so a burst of load
    from the machine's other users lands on every configuration alike."""
    height, width = frame.shape[:2]
    shape = input_shape("fixed", width, height)
    configs = [(t, w) for t in (1, 2) for w in (1, 2)]
    sessions = {t: bare_session(t, shape) for t in (1, 2)}
    rows: dict[tuple[int, int], dict[str, list[Any]]] = {
        c: {"one": [], "four": [], "floor": []} for c in configs
    }
    with ExitStack() as stack:
        servers = {c: stack.enter_context(serve(bench_profile(), threads=c[0], workers=c[1]))
                   for c in configs}
        for server in servers.values():
            server.rss.reset_peak()
        for _ in range(rounds):
            for (t, w), server in servers.items():
                rows[t, w]["floor"].append(sessions[t].measure(w, seconds / 2))
                for key, n in (("one", 1), ("four", 4)):
                    rows[t, w][key].append(asyncio.run(load(server.url, jpeg, "fixed", n,
                                                            seconds)))
        peaks = {c: s.rss.peak_mib for c, s in servers.items()}
    out = []
    for (t, w), got in rows.items():
        one, four = combine(got["one"], got["floor"]), combine(got["four"], got["floor"])
        out.append({"threads": t, "workers": w, "one": one, "four": four,
                    "rss_peak_mib": peaks[t, w]})
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_service", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true",
                        help="fixed mode only, 1 and 4 clients, 2 s per level, no sweep")
    parser.add_argument("--threads", type=int, default=None,
                        help="MOHE_THREADS of the main run (default unset: the service default)")
    parser.add_argument("--workers", type=int, default=1,
                        help="MOHE_INFERENCE_WORKERS of the main run (default 1)")
    parser.add_argument("--seconds", type=float, default=None,
                        help="seconds per load level and round (default 4; --quick 2)")
    parser.add_argument("--rounds", type=int, default=2,
                        help="bare/service rounds per level (default 2)")
    parser.add_argument("--no-sweep", action="store_true",
                        help="skip the threads (1, 2) x workers (1, 2) sweep")
    args = parser.parse_args(argv)
    seconds = args.seconds or (2.0 if args.quick else 4.0)
    frame = render_frame(bench_profile())
    jpeg = encode_jpeg(frame)
    plan = {"fixed": [1, 4]} if args.quick else {"fixed": [1, 2, 4, 8], "native": [1],
                                                  "tiles": [1, 4]}
    main_run = run_config(threads=args.threads, workers=args.workers, plan=plan,
                          rounds=args.rounds, seconds=seconds, frame=frame, jpeg=jpeg)
    report(main_run)
    print_table(
        "Input modes, 1280x720: frames/s (bare = Detector.detect on the decoded frame; "
        "service = /estimate, 1 client)",
        ["mode", "session.run ms", "detect ms", "bare fps", "service p50 ms", "service fps",
         ">= 20 fps"],
        [[mode, main_run["bare"][mode]["session_ms"], main_run["bare"][mode]["detect_ms"],
          1e3 / main_run["bare"][mode]["detect_ms"], levels[0]["p50"], levels[0]["fps"],
          "yes" if levels[0]["fps"] >= 20 else "no"]
         for mode, levels in main_run["levels"].items()],
    )
    swept: list[dict[str, Any]] = []
    if not (args.quick or args.no_sweep):
        swept = sweep(rounds=args.rounds, seconds=seconds, frame=frame, jpeg=jpeg)
        print_table(
            "Sweep, fixed 416, 1280x720 JPEG: ORT intra-op threads x inference workers "
            "(round-robin, side by side)",
            ["threads", "workers", "1c p50 ms", "1c p99 ms", "1c fps", "4c p50 ms", "4c p99 ms",
             "4c fps", "ovh 1c %", "4c/bare %", "peak MiB"],
            [[c["threads"], c["workers"], c["one"]["p50"], c["one"]["p99"], c["one"]["fps"],
              c["four"]["p50"], c["four"]["p99"], c["four"]["fps"], 100 * c["one"]["overhead"],
              100 * c["four"]["share"], c["rss_peak_mib"]] for c in swept],
        )
    path = write_json("bench_service", {"jpeg_bytes": len(jpeg), "main": main_run,
                                        "sweep": swept})
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

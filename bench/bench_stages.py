"""Where one /estimate request's time goes: each ``timings_ms`` stage at 1 client.

    python -m bench.bench_stages             # 70 requests per model (the first 10 dropped)
    python -m bench.bench_stages --quick     # 25 requests, the default model only

The 1280x720 benchmark JPEG goes to a ``mohe serve`` subprocess (default input mode, one
request at a time); printed per model: the client's p50 latency, the server's own
``timings_ms.total`` and each stage's median (decode, preprocess, inference, postprocess,
geometry), what is left of the total after the stages (the hops between threads), what is
left of the client's latency after the total (HTTP both ways, JSON), and the client's
latency over ``inference``: the overhead, whose target is at most 10 %. The three
residuals are taken per request, then their median: a median of the totals minus the
medians of the stages would put the spread of the session runs (tens of ms on a busy
machine) into the hops.

Then the CPU of a request outside its session runs, which a busy machine barely moves
(wall-clock ms it multiplies): the same frame through the service's staged path
(``MeasureService.run_async`` and the JSON body, no HTTP) in this process, on one ONNX
Runtime thread and one inference worker, so every session run is on the thread that
calls it; per request the process's CPU time less that thread's CPU time in the session
runs, median (``cpu outside``), beside the session runs' own CPU and the wall-clock p50.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

from app.models.quantize import int8_path
from bench._common import MODEL, print_table, serve, write_json
from bench._frames import bench_profile, encode_jpeg, render_frame

STAGES = ("decode", "preprocess", "inference", "postprocess", "geometry")


def residuals(timings: dict[str, float], client_ms: float) -> dict[str, float]:
    """One request's hops (its total less its stages), http (the client's latency less the
    total) and overhead % (the client's latency over its inference), from its
    ``timings_ms``."""
    total = timings["total"]
    return {
        "hops": total - sum(timings.get(s, 0.0) for s in STAGES),
        "http": client_ms - total,
        "ovh": (client_ms - timings["inference"]) / timings["inference"] * 100.0,
    }


def summarise(samples: list[tuple[float, dict[str, float]]]) -> dict[str, float]:
    """(client ms, ``timings_ms``) per request -> client p50 and the median of every
    ``timings_ms`` entry and of each request's `residuals`, ms."""
    stages: dict[str, list[float]] = {}
    for client_ms, timings in samples:
        for name, value in (timings | residuals(timings, client_ms)).items():
            stages.setdefault(name, []).append(value)
    out = {name: statistics.median(values) for name, values in stages.items()}
    out["client_p50"] = statistics.median(client_ms for client_ms, _ in samples)
    return out


def stage_medians(url: str, jpeg: bytes, requests: int, warm: int) -> dict[str, float]:
    """`summarise` of ``requests`` requests (after ``warm`` unmeasured ones), ms."""
    samples: list[tuple[float, dict[str, float]]] = []
    with httpx.Client(base_url=url, timeout=60.0) as client:
        for k in range(warm + requests):
            t0 = time.perf_counter()
            r = client.post("/estimate?camera=bench", content=jpeg,
                            headers={"Content-Type": "image/jpeg"})
            elapsed = (time.perf_counter() - t0) * 1e3
            r.raise_for_status()
            if k < warm:
                continue
            samples.append((elapsed, {n: float(v) for n, v in r.json()["timings_ms"].items()}))
    return summarise(samples)


class _TimedDetector:
    """A detector whose session runs add their thread's CPU seconds to ``cpu_s``."""

    def __init__(self, detector: Any) -> None:
        self._detector = detector
        self.cpu_s: list[float] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self._detector, name)

    def infer(self, job: Any, *, shared: bool = False) -> Any:
        start = time.thread_time()
        try:
            return self._detector.infer(job, shared=shared)
        finally:
            self.cpu_s.append(time.thread_time() - start)


def frame_cpu(model: Path, jpeg: bytes, requests: int, warm: int) -> dict[str, float]:
    """CPU ms of one request outside its session runs (median), the session runs' CPU ms
    and the wall-clock p50 ms: ``requests`` frames through ``MeasureService.run_async`` in
    this process on one ONNX Runtime thread (see the module docstring)."""
    from app.core.config import Settings
    from app.pipeline.detector_sessions import load_detector
    from app.pipeline.options import EstimateOptions
    from app.pipeline.service import MeasureService

    profile = bench_profile()
    timed: list[_TimedDetector] = []

    def loader(spec: Any, settings: Settings) -> Any:
        timed.append(_TimedDetector(load_detector(spec, settings)))
        return timed[-1]

    with tempfile.TemporaryDirectory(prefix="mohe-bench-") as tmp:
        data = profile.model_dump(mode="json", exclude_none=True)
        (Path(tmp) / f"{profile.id}.json").write_text(json.dumps(data))
        settings = Settings(calibrations=Path(tmp), model=model, default_camera=profile.id,
                            threads=1, inference_workers=1)
        service = MeasureService(settings, loader=loader)
        try:
            service.load()
            service.warm_up()
            entry = service.camera(profile.id)

            async def run() -> tuple[list[float], list[float], list[float]]:
                outside, session, wall = [], [], []
                for k in range(warm + requests):
                    cpu0, wall0, runs = time.process_time(), time.perf_counter(), \
                        len(timed[0].cpu_s)
                    measured = await service.run_async(
                        jpeg, entry, service.check(entry, EstimateOptions()))
                    json.dumps(measured.body)
                    cpu = time.process_time() - cpu0
                    if k >= warm:
                        own = sum(timed[0].cpu_s[runs:])
                        outside.append((cpu - own) * 1e3)
                        session.append(own * 1e3)
                        wall.append((time.perf_counter() - wall0) * 1e3)
                return outside, session, wall

            outside, session, wall = asyncio.run(run())
        finally:
            service.close()
    return {"cpu_outside_ms": statistics.median(outside),
            "session_cpu_ms": statistics.median(session), "wall_p50_ms": statistics.median(wall)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_stages", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="25 requests, default model only")
    args = parser.parse_args(argv)
    requests, warm = (25, 5) if args.quick else (70, 10)
    models = {"int8": int8_path(MODEL)} if args.quick else {
        "int8": int8_path(MODEL), "fp32": MODEL}
    profile = bench_profile()
    jpeg = encode_jpeg(render_frame(profile))
    rows, results = [], {}
    for name, model in models.items():
        with serve(profile, threads=None, workers=None, model=model) as server:
            got = stage_medians(server.url, jpeg, requests, warm)
        results[name] = got
        rows.append([name, got["client_p50"], got["total"], *(got.get(s, 0.0) for s in STAGES),
                     got["hops"], got["http"], got["ovh"]])
    print_table(
        f"/estimate stages at 1 client, 1280x720 JPEG ({len(jpeg)} bytes), default input mode, "
        f"medians of {requests} requests, ms",
        ["model", "client p50", "total", *STAGES, "hops", "http", "ovh %"], rows,
    )
    print("  hops, http and ovh % are medians of each request's own: hops = total - stages, "
          "http = client - total, ovh % = (client - inference) / inference; the target is "
          "<= 10 %")
    cpu_rows, cpu = [], {}
    for name, model in models.items():
        cpu[name] = got = frame_cpu(model, jpeg, requests, warm)
        cpu_rows.append([name, got["cpu_outside_ms"], got["session_cpu_ms"], got["wall_p50_ms"]])
    print_table(
        f"CPU of one request in this process (run_async + JSON body, no HTTP), one ONNX "
        f"Runtime thread, medians of {requests} requests, ms",
        ["model", "cpu outside", "session cpu", "wall p50"], cpu_rows,
    )
    print("  cpu outside = the process's CPU time less the session runs' (decode, pre- and "
          "post-processing, geometry, the hand-offs, JSON): what the service adds, in CPU")
    path = write_json("bench_stages", {"requests": requests, "results": results, "cpu": cpu})
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

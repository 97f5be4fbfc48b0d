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
"""

from __future__ import annotations

import argparse
import statistics
import time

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
    path = write_json("bench_stages", {"requests": requests, "results": results})
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

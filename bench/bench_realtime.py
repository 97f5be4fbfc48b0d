"""Real time on two cores: every input mode through /estimate against the bare session.

    python -m bench.bench_realtime               # 2 rounds of 3 s per level
    python -m bench.bench_realtime --quick       # 1 round of 2 s, guided and tiles only

One server per model (the fp32 NanoDet-m and its INT8 copy) is up for the whole run; for
each (model, input mode) and round, in this order and seconds apart, so a burst of load
from the machine's other users hits the ratios' two halves alike:

- the bare fp32 416x416 ``session.run`` (the yardstick), median ms;
- the bare session-bound floor of the mode: the very tensors ``Detector.prepare`` builds
  for the benchmark frame in that mode, run back to back on a plain session of the model
  (ms per frame; its inverse is the session-bound rate);
- /estimate with the 1280x720 JPEG at 1 client, then at 4 clients.

The model servers run the service's defaults (MOHE_INFERENCE_WORKERS=2: a lone frame's run
on every thread, overlapping frames' runs on a one-thread session each). Two more servers
run the INT8 model in the default mode only, against the same session-bound floor (a
default-threads session): ``int8 w1`` with MOHE_INFERENCE_WORKERS=1 (the default before:
one frame in the session at a time), and ``int8 1x2`` with MOHE_THREADS=1 and
MOHE_INFERENCE_WORKERS=2 (every run on one thread, the many-clients setting before).

Printed per (model, mode): p50 / p95 latency and fps at 1 client, fps at 4 clients, the
bare 416 p50, p50 / bare 416 (target <= 2.5 for the default mode), overhead over the
response's own ``timings_ms.inference`` at 1 client (target <= 10 %), 4-client fps over the
session-bound rate (target >= 90 %), and recall / MAE % on the KITTI dev split from
``bench/results/eval_modes.json`` (written by ``bench.bench_eval_modes``, which
``python -m bench`` runs first). Ratios are medians over rounds; the machine is shared, so
compare within one run only.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import time
from collections.abc import Sequence
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from app.detection.detector import Detector
from app.models.quantize import int8_path
from app.pipeline.estimate import prepare_frame
from app.pipeline.options import EstimateOptions
from app.pipeline.plan import plan_image
from bench._common import MODEL, print_table, serve, write_json
from bench._frames import bench_profile, encode_jpeg, render_frame
from bench.bench_service import Level, load

RESULTS = Path(__file__).resolve().parent / "results"
MODES = ("fixed", "native", "tiles", "guided")
DEFAULT_MODE = ("int8", "guided")
#: Extra rows of the default model and mode: name -> (MOHE_THREADS, MOHE_INFERENCE_WORKERS).
VARIANTS = {"int8 w1": (None, 1), "int8 1x2": (1, 2)}


class ModeFloor:
    """A plain ONNX Runtime session running one frame's model inputs back to back."""

    def __init__(self, model: Path, tensors: Sequence[npt.NDArray[np.float32]]) -> None:
        import onnxruntime as ort

        self._session = ort.InferenceSession(str(model), providers=["CPUExecutionProvider"])
        name = self._session.get_inputs()[0].name
        self._feeds = [{name: t} for t in tensors]
        for _ in range(2):
            self.run()

    def run(self) -> None:
        for feed in self._feeds:
            self._session.run(None, feed)

    def median_ms(self, seconds: float) -> float:
        """Median ms of one frame's runs over ``seconds`` (at least 3 frames)."""
        times: list[float] = []
        deadline = time.perf_counter() + seconds
        while time.perf_counter() < deadline or len(times) < 3:
            t0 = time.perf_counter()
            self.run()
            times.append(time.perf_counter() - t0)
        return statistics.median(times) * 1e3


def mode_tensors(
    model: Path, frame: npt.NDArray[np.uint8], mode: str
) -> list[npt.NDArray[np.float32]]:
    """Copies of the inputs the service builds for ``frame`` of the bench camera in ``mode``."""
    detector = Detector.from_path(model)
    options = EstimateOptions(input_mode=mode)
    job = prepare_frame(frame, plan_image(frame, bench_profile(), detector, options), detector)
    return [item.tensor.copy() for item in job.prepared.inputs]


def accuracy() -> dict[tuple[str, str], dict[str, Any]]:
    """(model, mode) -> the bench_eval_modes row, if that script has written its results."""
    path = RESULTS / "eval_modes.json"
    if not path.is_file():
        return {}
    rows = json.loads(path.read_text())["rows"]
    return {(r.get("model", "fp32"), r["mode"]): r for r in rows}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_realtime", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true",
                        help="one round of 2 s, tiles and guided only")
    parser.add_argument("--seconds", type=float, default=None,
                        help="seconds per load level (default 3; --quick 2)")
    parser.add_argument("--rounds", type=int, default=None, help="rounds (default 2; --quick 1)")
    args = parser.parse_args(argv)
    seconds = args.seconds or (2.0 if args.quick else 3.0)
    rounds = args.rounds or (1 if args.quick else 2)
    frame = render_frame(bench_profile())
    jpeg = encode_jpeg(frame)
    models = {"fp32": MODEL}
    if int8_path(MODEL).is_file():
        models["int8"] = int8_path(MODEL)
    else:
        print(f"no {int8_path(MODEL)} (mohe models fetch makes it): fp32 only")
    modes = ("tiles", "guided") if args.quick else MODES
    plan = [(m, mode) for m in models for mode in modes if m == "fp32" or mode in (
        "tiles", "guided")]
    # name -> (model, MOHE_THREADS, MOHE_INFERENCE_WORKERS), None: the service's default;
    # the variants run the default mode against the same floor.
    configs: dict[str, tuple[str, int | None, int | None]] = {
        m: (m, None, None) for m in models}
    if "int8" in models:
        for name, (threads, workers) in VARIANTS.items():
            configs[name] = ("int8", threads, workers)
            plan.append((name, "guided"))
    bare416 = ModeFloor(MODEL, [np.random.default_rng(0).normal(
        size=(1, 3, 416, 416)).astype(np.float32)])
    # One floor session per (model, mode): the variant rows share the default's.
    sessions: dict[tuple[str, str], ModeFloor] = {}
    for m, mode in plan:
        model = configs[m][0]
        if (model, mode) not in sessions:
            sessions[model, mode] = ModeFloor(models[model],
                                              mode_tensors(models[model], frame, mode))
    floors = {(m, mode): sessions[configs[m][0], mode] for m, mode in plan}
    samples: dict[tuple[str, str], dict[str, list[Any]]] = {
        key: {"bare416": [], "floor": [], "one": [], "four": []} for key in plan}
    with ExitStack() as stack:
        servers = {name: stack.enter_context(serve(bench_profile(), threads=threads,
                                                   workers=workers, model=models[m]))
                   for name, (m, threads, workers) in configs.items()}
        for _ in range(rounds):
            for key in plan:
                got = samples[key]
                got["bare416"].append(bare416.median_ms(seconds / 3))
                got["floor"].append(floors[key].median_ms(seconds / 3))
                url = servers[key[0]].url
                got["one"].append(asyncio.run(load(url, jpeg, key[1], 1, seconds)))
                got["four"].append(asyncio.run(load(url, jpeg, key[1], 4, seconds)))
    scores = accuracy()
    rows, out = [], []
    for key in plan:
        got = samples[key]
        one = [lv.summary() for lv in got["one"]]
        four = [lv.summary() for lv in got["four"]]
        pooled = Level(1, [x for lv in got["one"] for x in lv.latencies_s],
                       [x for lv in got["one"] for x in lv.inference_ms], 1.0)
        lat = np.asarray(pooled.latencies_s) * 1e3
        p50, p95 = float(np.percentile(lat, 50)), float(np.percentile(lat, 95))
        ratio = statistics.median(s["p50"] / b for s, b in zip(one, got["bare416"], strict=True))
        share = statistics.median(
            s["fps"] * f / 1e3 for s, f in zip(four, got["floor"], strict=True))
        acc = scores.get((configs[key[0]][0], key[1]), {})
        entry = {
            "model": key[0], "mode": key[1], "p50_ms": p50, "p95_ms": p95,
            "fps_1": statistics.median(s["fps"] for s in one),
            "fps_4": statistics.median(s["fps"] for s in four),
            "bare416_ms": statistics.median(got["bare416"]),
            "floor_ms": statistics.median(got["floor"]),
            "p50_over_bare416": ratio,
            "overhead_1": statistics.median(s["overhead_vs_response_inference"] for s in one),
            "share_4": share,
            "recall": acc.get("recall", float("nan")),
            "mae_pct": acc.get("mae_pct", float("nan")),
        }
        out.append(entry)
        rows.append([
            key[0], key[1] + (" *" if key == DEFAULT_MODE else ""), p50, p95, entry["fps_1"],
            entry["fps_4"], entry["bare416_ms"], entry["p50_over_bare416"], entry["floor_ms"],
            100 * entry["overhead_1"], 100 * share, 100 * entry["recall"], entry["mae_pct"],
        ])
    print_table(
        f"/estimate, 1280x720 JPEG ({len(jpeg)} bytes), {rounds} round(s) of {seconds:g} s per "
        "level; * = the default (INT8, guided)",
        ["model", "mode", "p50 ms", "p95 ms", "fps 1c", "fps 4c", "bare416 ms",
         "p50/bare416", "floor ms", "ovh 1c %", "4c/floor %", "recall %", "MAE %"],
        rows,
    )
    if "int8" in models:
        print("  int8 w1: the default model and mode under MOHE_INFERENCE_WORKERS=1 (one frame "
              "in the session at a time); int8 1x2: under MOHE_THREADS=1 "
              "MOHE_INFERENCE_WORKERS=2 (every run on one thread); both against the same floor")
    print("  targets: default p50/bare416 <= 2.5; overhead over timings_ms.inference <= 10 % at "
          "1 client; 4 clients >= 90 % of the session-bound rate (1000 / floor ms); recall and "
          "MAE from bench_eval_modes (KITTI dev split, clean cars + pedestrians)")
    if not scores:
        print("  (no bench/results/eval_modes.json: run python -m bench.bench_eval_modes first)")
    path = write_json("bench_realtime", {"jpeg_bytes": len(jpeg), "rounds": rounds,
                                         "seconds": seconds, "rows": out})
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

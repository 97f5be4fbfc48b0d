"""The paper's Table 3 for our detector input modes: height error and time per frame.

For each input mode (fixed 416, native, tiles, guided) and model (the embedded NanoDet-m
in fp32, and its INT8 copy when ``mohe models fetch`` has made it) the detector runs over the KITTI
development split (object/, per-frame road plane, the paper's formula) through the same
pipeline as ``/estimate``; prints mean |height error| over clean matched cars and
pedestrians, recall, and the pipeline's ms per frame (detector + HE-Net, image decoding
excluded), then writes ``bench/results/eval_modes.json`` and ``eval_modes.png``.

    python -m bench.bench_eval_modes [--quick] [--data ../shared/data/kitti] [--threads N]
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import numpy as np

from app.core.choices import INPUT_MODES

MODES = INPUT_MODES
DEFAULT_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "kitti"
RESULTS = Path(__file__).resolve().parent / "results"


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; returns the exit code."""
    parser = argparse.ArgumentParser(prog="python -m bench.bench_eval_modes",
                                     description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--quick", action="store_true", help="first 3 frames, one pass")
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="KITTI folder")
    parser.add_argument("--method", default="mohe", choices=("mohe", "vertical"))
    parser.add_argument("--threads", type=int, default=None, help="ONNX Runtime intra-op threads")
    parser.add_argument("--repeat", type=int, default=2,
                        help="timed passes per mode after one warm-up pass (default 2)")
    args = parser.parse_args(argv)

    from app.core.config import Settings
    from app.core.paths import DEFAULT_MODEL_PATH
    from app.evaluation.report import ObjectScores, class_statistics
    from app.evaluation.runner import (
        detector_options,
        frame_profile,
        object_frames,
        score_frames,
    )
    from app.models.provision import ensure_default_model
    from app.models.quantize import int8_path
    from app.pipeline.options import EstimateOptions
    from app.pipeline.service import MeasureService

    root = args.data / "object"
    if not root.is_dir():
        print(f"no KITTI object folder at {root}; pass --data")
        return 2
    frames = object_frames(root)[: 3 if args.quick else None]
    planes = [f.plane_cam0 for f in frames if f.plane_cam0 is not None]
    if len(planes) != len(frames):
        print(f"{root}: every frame needs a planes/ file for this benchmark")
        return 2
    home = Settings().home
    fp32 = ensure_default_model(home / DEFAULT_MODEL_PATH)
    models = {"fp32": fp32}
    if int8_path(fp32).is_file():
        models["int8"] = int8_path(fp32)
    else:
        print(f"no {int8_path(fp32)} (mohe models fetch makes it): fp32 rows only")
    services = {k: MeasureService(Settings(threads=args.threads, model=path))
                for k, path in models.items()}
    detectors = {k: svc.detector_for(svc.resolve(frame_profile(frames[0], planes[0])))
                 for k, svc in services.items()}
    repeat = 1 if args.quick else max(1, args.repeat)
    rows: list[dict[str, float | str | int]] = []
    for (precision, detector), mode in itertools.product(detectors.items(), MODES):
        options = detector_options(EstimateOptions(method=args.method, input_mode=mode))
        service = services[precision]
        passes = [list(score_frames(frames, planes, options, service=service, input_mode=mode))
                  for _ in range(repeat + (0 if args.quick else 1))]
        timed = passes if args.quick else passes[1:]  # the first pass warms ONNX Runtime up
        ms = np.array([[r.pipeline_ms for r in p] for p in timed])
        stats = {s.name: s for s in class_statistics(
            ObjectScores.concat([r.scores for r in passes[-1]]), types=("Car", "Pedestrian"))}
        car, ped, both = stats.get("Car"), stats.get("Pedestrian"), stats["all"]
        rows.append({
            "mode": mode,
            "model": precision,
            "input": f"{detector.info.input_size}x{detector.info.input_size}" if mode == "fixed"
            else {"native": "frame", "tiles": "tiles", "guided": "band"}[mode],
            "mean_abs_error_cm": both.mae_m * 100,
            "mae_pct": both.mae_pct,
            "car_mae_cm": car.mae_m * 100 if car else float("nan"),
            "pedestrian_mae_cm": ped.mae_m * 100 if ped else float("nan"),
            "recall": both.recall,
            "matched": both.matched,
            "objects": both.objects,
            "ms_per_frame": float(ms.mean()),
            "fps": 1000.0 / float(ms.mean()),
        })
    _print(rows, len(frames), args.method)
    RESULTS.mkdir(parents=True, exist_ok=True)
    meta = {"frames": len(frames), "method": args.method,
            "models": {k: d.info.name for k, d in detectors.items()},
            "providers": list(detectors["fp32"].info.providers), "threads": args.threads,
            "quick": args.quick, "scored": "clean Car + Pedestrian, per-frame plane"}
    (RESULTS / "eval_modes.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    _plot(rows, RESULTS / "eval_modes.png")
    print(f"wrote {RESULTS / 'eval_modes.json'} and {RESULTS / 'eval_modes.png'}")
    return 0


def _print(rows: list[dict[str, float | str | int]], frames: int, method: str) -> None:
    print(f"KITTI object, {frames} frames, method {method}, clean cars + pedestrians")
    print(f"{'mode':<7} {'model':<5} {'input':>8} {'mean err cm':>11} {'MAE %':>6} {'car cm':>7} "
          f"{'ped cm':>7} {'recall':>7} {'ms':>8} {'fps':>6}")
    for r in rows:
        print(f"{r['mode']:<7} {r['model']:<5} {r['input']:>8} {r['mean_abs_error_cm']:>11.2f} "
              f"{r['mae_pct']:>6.1f} {r['car_mae_cm']:>7.2f} {r['pedestrian_mae_cm']:>7.2f} "
              f"{float(r['recall']) * 100:>6.0f}% {r['ms_per_frame']:>8.1f} {r['fps']:>6.2f}")


def _plot(rows: list[dict[str, float | str | int]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for r in rows:
        ax.scatter(float(r["ms_per_frame"]), float(r["mean_abs_error_cm"]), s=40)
        ax.annotate(f"{r['mode']} {r['model']} (recall {float(r['recall']) * 100:.0f}%)",
                    (float(r["ms_per_frame"]), float(r["mean_abs_error_cm"])),
                    textcoords="offset points", xytext=(6, 4), fontsize=8)
    ax.set_xlabel("pipeline ms per frame (CPU)")
    ax.set_ylabel("mean |height error| (cm), matched clean objects")
    ax.set_title("detector input mode: error vs speed (KITTI object)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())

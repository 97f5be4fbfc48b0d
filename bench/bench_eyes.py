"""What the better eyes cost per frame: plausibility, keypoints, and CenterNet against NanoDet-m.

One MeasureService per model runs the same 1280x720 frame (bench/_frames.py, one person,
every class measured) round-robin across the variants, so a machine shared with other work
slows each of them alike. Variants:

- ``nanodet-m tiles, no check`` — ``include_implausible=true``, the path as it was before
  the plausibility check;
- ``nanodet-m tiles`` — the default path;
- ``nanodet-m tiles + keypoints`` — ``people=keypoints``: MoveNet Lightning on each
  plausible person, as the service runs it;
- ``nanodet-m fixed``, ``centernet fixed`` and ``centernet tiles``.

Prints median and p90 ms of ``timings_ms.total``, the median of its ``geometry`` stage (HE-Net
and the plausibility check) and of ``pose`` (MoveNet), and writes bench/results/eyes.json.

    python -m bench.bench_eyes [--quick]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from app.core.config import Settings
from app.core.paths import package_model_path
from app.pipeline.estimate import FrameResult
from app.pipeline.options import EstimateOptions
from app.pipeline.service import MeasureService
from bench._common import print_table, write_json
from bench._frames import bench_profile, render_frame


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="5 rounds instead of 20")
    args = parser.parse_args(argv)
    rounds = 5 if args.quick else 20

    profile = bench_profile().model_copy(update={"classes": None})
    frame = render_frame(profile)
    settings = Settings()
    models = settings.home / "models"
    nanodet = MeasureService(Settings(calibrations=Path(tempfile.mkdtemp())))
    centernet = MeasureService(Settings(calibrations=Path(tempfile.mkdtemp()),
                                        model=package_model_path("centernet", models)))

    def run(service: MeasureService, **options: object) -> Callable[[], FrameResult]:
        opts = EstimateOptions.model_validate(options)
        return lambda: service.run(frame, profile, opts).result

    variants: dict[str, Callable[[], FrameResult]] = {
        "nanodet-m tiles, no check": run(nanodet, input_mode="tiles", include_implausible=True),
        "nanodet-m tiles (default)": run(nanodet, input_mode="tiles"),
        "nanodet-m tiles + keypoints": run(nanodet, input_mode="tiles", people="keypoints"),
        "nanodet-m fixed": run(nanodet, input_mode="fixed"),
        "centernet fixed": run(centernet, input_mode="fixed"),
        "centernet tiles": run(centernet, input_mode="tiles"),
    }
    times: dict[str, list[float]] = {name: [] for name in variants}
    stages: dict[str, dict[str, list[float]]] = {
        name: {"geometry": [], "pose": []} for name in variants
    }
    people: dict[str, int] = {}
    for fn in variants.values():  # warm-up
        fn()
    for _ in range(rounds):
        for name, fn in variants.items():
            result = fn()
            times[name].append(result.timings_ms["total"])
            for stage, values in stages[name].items():
                values.append(result.timings_ms.get(stage, 0.0))
            people[name] = int(np.isfinite(result.heights.height_m).sum())
    base = statistics.median(times["nanodet-m tiles, no check"])
    rows = [
        (name, f"{statistics.median(t):.1f}", f"{np.percentile(t, 90):.1f}",
         f"{(statistics.median(t) / base - 1) * 100:+.0f} %",
         f"{statistics.median(stages[name]['geometry']):.2f}",
         f"{statistics.median(stages[name]['pose']):.1f}", people[name])
        for name, t in times.items()
    ]
    print_table(f"1280x720 frame, {rounds} rounds, ms per frame (timings_ms.total)",
                ("variant", "median", "p90", "vs no check", "geometry", "pose", "measured"),
                rows)
    write_json("eyes", {"rounds": rounds, "ms": times, "stages_ms": stages,
                        "measured": people})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

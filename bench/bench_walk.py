"""Walk calibration on synthetic scenes: the issue's targets, measured over random cameras.

Each trial draws a camera (2–10 m up, pitch 5–40°, roll ±5°, focal 600–2500 px, 1920×1080),
a walker of known height (1.60–1.90 m) seen 10–30 times with 1–2 px noise on head and foot
and 20 % outlier pairs, and fits the camera with ``fit_walk`` — once with the focal length
given, once fitted. Five other people (1.50–1.95 m, 15 noisy views each) are then measured
with the fitted camera (method vertical) and each one's height is the σ-weighted Huber
mean of their per-frame heights, as a track's height. A third fit uses no known height but
the person prior (walkers of 1.62–1.78 m, 3 tracks), to show what the prior alone gives.

    python -m bench.bench_walk [--trials 200] [--quick]

Targets (issue 11): camera height within 2 % and pitch within 0.5° with a known walker;
other people within 1 % of their heights. Prints tables, writes bench/results/walk.json.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

from app.calibration.chessboard import CalibrationError
from app.calibration.walk import WalkFit, fit_walk, verdict
from app.geometry.henet import estimate_heights_from_points
from app.geometry.uncertainty import mount_geometry
from app.tracking.robust import huber_location
from bench._common import print_table, write_json
from bench.walk_scenes import Camera, random_camera, visible_walk

OTHERS = 5
OTHER_VIEWS = 15


def measure_others(rng: np.random.Generator, camera: Camera, fit: WalkFit) -> list[float]:
    """Relative errors of OTHERS people's robust heights measured with the fitted camera."""
    geometry = mount_geometry(camera.image_size, fit.K, fit.pose)
    errors = []
    for _ in range(OTHERS):
        true_h = float(rng.uniform(1.50, 1.95))
        walk = visible_walk(rng, camera, OTHER_VIEWS, true_h, noise_px=float(rng.uniform(1, 2)))
        est = estimate_heights_from_points(walk.foot_px, walk.head_px, geometry,
                                           method="vertical", sigma_px=1.5)
        robust = huber_location(est.height_m[None, :], est.height_sigma_m[None, :])[0]
        errors.append(float(robust / true_h - 1.0))
    return errors


def run_trial(rng: np.random.Generator, mode: str) -> dict[str, Any]:
    while True:
        try:
            return _trial(rng, mode)
        except RuntimeError:  # a camera that never sees a person whole: draw another
            continue


def _trial(rng: np.random.Generator, mode: str) -> dict[str, Any]:
    camera = random_camera(rng)
    n = int(rng.integers(10, 31))
    noise = float(rng.uniform(1, 2))
    if mode == "prior":
        heights = np.repeat(rng.uniform(1.62, 1.78, 3), -(-n // 3))[:n]
        walk = visible_walk(rng, camera, n, heights, noise_px=noise, outlier_share=0.2)
        track = np.repeat(np.arange(3), -(-n // 3))[:n]
        kwargs: dict[str, Any] = {"track": track, "focal_px": camera.focal_px}
    else:
        walker = float(rng.uniform(1.60, 1.90))
        walk = visible_walk(rng, camera, n, walker, noise_px=noise, outlier_share=0.2)
        kwargs = {"height_m": walker,
                  "focal_px": camera.focal_px if mode == "known focal" else None}
    start = time.perf_counter()
    try:
        fit = fit_walk(walk.head_px, walk.foot_px, camera.image_size, sigma_px=1.5, **kwargs)
    except CalibrationError as exc:
        return {"refused": str(exc)}
    ms = (time.perf_counter() - start) * 1e3
    found = ~fit.inlier
    return {
        "refused": None, "ms": ms, "n": n,
        "verdict": verdict(fit, camera.image_size, walk.foot_px)[0],
        "height_err": fit.height_m / camera.height_m - 1.0,
        "pitch_err": fit.pitch_deg - camera.pitch_deg,
        "roll_err": fit.roll_deg - camera.roll_deg,
        "focal_err": fit.focal_px / camera.focal_px - 1.0,
        "height_sigma_rel": fit.sigma["height_m"] / fit.height_m,
        "outliers_found": int((found & walk.outlier).sum()),
        "outliers": int(walk.outlier.sum()),
        "inliers_dropped": int((found & ~walk.outlier).sum()),
        "others": measure_others(rng, camera, fit),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_walk", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=200)
    parser.add_argument("--quick", action="store_true", help="20 trials")
    parser.add_argument("--seed", type=int, default=11)
    args = parser.parse_args(argv)
    trials = 20 if args.quick else args.trials
    rows = []
    verdict_rows = []
    payload: dict[str, Any] = {"trials": trials, "seed": args.seed, "modes": {}}
    for mode in ("known focal", "fitted focal", "prior"):
        rng = np.random.default_rng(args.seed)
        results = [run_trial(rng, mode) for _ in range(trials)]
        ok = [r for r in results if r["refused"] is None]
        h = np.abs([r["height_err"] for r in ok]) * 100
        p = np.abs([r["pitch_err"] for r in ok])
        others = np.abs([e for r in ok for e in r["others"]]) * 100
        sure = [r for r in ok if r["verdict"] == "well determined"]
        hs = np.abs([r["height_err"] for r in sure]) * 100
        ps = np.abs([r["pitch_err"] for r in sure])
        verdict_rows.append([
            mode, f"{len(sure)}/{len(ok)}",
            f"{100 * np.mean((hs <= 2) & (ps <= 0.5)):.0f} %" if sure else "-",
            f"{100 * np.mean((h <= 2) & (p <= 0.5)):.0f} %",
        ])
        rows.append([
            mode, f"{len(ok)}/{trials}",
            f"{np.median(h):.2f} / {np.percentile(h, 90):.2f}", f"{100 * np.mean(h <= 2):.0f} %",
            f"{np.median(p):.2f} / {np.percentile(p, 90):.2f}", f"{100 * np.mean(p <= 0.5):.0f} %",
            f"{np.median(others):.2f} / {np.percentile(others, 90):.2f}",
            f"{100 * np.mean(others <= 1):.0f} %",
            f"{sum(r['outliers_found'] for r in ok)}/{sum(r['outliers'] for r in ok)}",
            sum(r["inliers_dropped"] for r in ok),
            f"{np.median([r['ms'] for r in ok]):.0f}",
        ])
        refusals: dict[str, int] = {}
        for r in results:
            if r["refused"] is not None:
                key = r["refused"].split(";")[0].split("(")[0][:60]
                refusals[key] = refusals.get(key, 0) + 1
        payload["modes"][mode] = {"results": results, "refusals": refusals}
    print_table(
        f"walk calibration, {trials} random cameras per row (median / p90; share within target)",
        ["heights", "fitted", "|Δh| %", "≤ 2 %", "|Δpitch| °", "≤ 0.5°", "others |e| %",
         "≤ 1 %", "outliers found", "good dropped", "ms"],
        rows,
    )
    print_table(
        "the verdict: fits it calls 'well determined' (1.70 m person ±1 % at the far "
        "distance) and their share within both targets",
        ["heights", "well determined", "within 2 % and 0.5°", "all fits within"], verdict_rows,
    )
    for mode, data in payload["modes"].items():
        for reason, count in data["refusals"].items():
            print(f"  refused ({mode}): {count} × {reason}")
    write_json("walk", payload)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Walk calibration on synthetic scenes like real CCTV: random cameras, barrel lenses, gait.

Each trial draws a camera (2–10 m up, pitch 10–25°, roll ±5°, focal 600–2500 px,
1920×1080) with a barrel lens of k1 in [−0.35, 0] (OpenCV's k1; limited, for wide lenses,
to what stays monotonic to the image corner: κ = k1 (R/f)² ≥ −0.12), a walker of known
height (1.60–1.90 m) seen 10–30 times with 1–2 px marking noise, a per-frame gait and
posture scatter of 1.7 cm and 20 % outlier pairs, and fits the camera with ``fit_walk`` —
with the focal length given, with it fitted, and with no height known but the person
prior (3 tracks of 1.62–1.78 m). Three more rows: "part view", the walker crossing only
the far half of the ground in view (feet in the upper half of the lower two thirds),
focal fitted, for the σ of people outside the covered region; and "+ frame", the same
walks with a frame of the scene whose straight edges the fit gets (4 plumb edges, 2–6 m
tall, and 3 lines on the ground, as chains through the lens with 0.7 px noise), and "+
passers-by", the same walks with two more people of unknown height (10 views each, same
noise, gait and outliers) whose tracks shape the geometry, as in ``auto``. Two rows walk
as docs/calibration.md asks an installer to ("guide's walk": filmed from near to far,
zig-zagging across the view in 3 legs, 40 frames kept evenly along it, as ``auto`` keeps at
most 40 a track, with a frame of the scene), with the lens's focal length given (from its
datasheet) and fitted. Five
other people (1.50–1.95 m, 15 views each, the same noise and gait) are then measured with
the fitted camera (method vertical, through the fitted lens); each one's height is the
mean of their per-frame heights (the anchor's protocol), and its σ the calibration's σ at
their median place (the fit's joint covariance of mount, focal length and k1, its model
floor and coverage term, as HE-Net states it) with the per-frame scatter over √15. The
camera height's own stated σ (its covariance and model floor) is scored too: "h in 1σ / 2σ".
The third table scores three more people a trial, each crossing one strip of the ground
(feet within 3 % of the image height about a random row, as people crossing a pavement the
walker never used), inside and outside the covered region, with and without the
extrapolation term: every view of them is as far out as their median one.

    python -m bench.bench_walk [--trials 200] [--quick] [--baseline old_walk.py]

Targets: camera height within 2 % in 95 % of trials with a known walker; other people
within their 1σ 68 % of the time and within 2σ 95 %, inside the covered region and
outside it (the second and third tables). ``--baseline`` runs a walk module
of another version (its ``fit_walk`` with the arguments it takes) on the same scenes.
Prints tables, writes bench/results/walk.json.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import sys
import time
from dataclasses import is_dataclass, replace
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from app.calibration.errors import CalibrationError
from app.calibration.lens import centred_k
from app.calibration.walk import radial_undistort
from app.geometry.calibrated import EXTRAPOLATION_REL, Coverage
from app.geometry.henet import estimate_heights_from_points
from app.geometry.pose import GroundPose
from app.geometry.uncertainty import mount_geometry
from bench._common import print_table, write_json
from bench.walk_scenes import IMAGE_SIZE, Camera, Walk, scene_edges, visible_walk, zigzag_walk

OTHERS = 5
OTHER_VIEWS = 15
POSTURE_M = 0.017
K1_RANGE = (-0.35, 0.0)
KAPPA_MIN = -0.12
MODES = ("known focal", "fitted focal", "prior", "part view", "known focal + frame",
         "fitted focal + frame", "known focal + passers-by", "fitted focal + passers-by",
         "guide's walk, known focal + frame", "guide's walk, fitted focal + frame")
# "part view": the walker crosses only the far half of the ground in view (feet in these
# shares of the image rows), the focal length fitted; the others walk everywhere, most of
# them outside the region the calibration covered.
PART_VIEW_ROWS = (1.0 / 3.0, 2.0 / 3.0)
# "+ frame": the same walks (and others) as without, and a frame of the scene whose straight
# edges the fit gets: PLUMB_EDGES vertical ones and GROUND_LINES on the ground (chains of
# 40 points, EDGE_NOISE_PX noise, through the lens).
PLUMB_EDGES = 4
GROUND_LINES = 3
EDGE_NOISE_PX = 0.7
# "+ passers-by": the same walks, and PASSERS people of unknown height (1.50–1.95 m, as
# tracks: PASSER_VIEWS rows each, the same noise, gait and outliers) seen during the walk,
# who shape the geometry as every track does in `mohe calibrate auto`.
PASSERS = 2
PASSER_VIEWS = 10
# "guide's walk": the walk-through docs/calibration.md asks an installer for, filmed and
# calibrated with `auto`: near to far, zig-zagging across the view in GUIDE_LEGS legs,
# GUIDE_VIEWS frames kept evenly along it (auto's most per track), with a frame of the
# scene; the lens from its datasheet (known focal) or not (fitted).
GUIDE_VIEWS = 40
GUIDE_LEGS = 3
# The third table: STRIP_PEOPLE more people per trial, each crossing the view along one strip
# of the ground (feet within STRIP_ROWS of the image height), as people crossing a
# pavement the walker never used: the test of the extrapolation term.
STRIP_PEOPLE = 3
STRIP_ROWS = 0.03


def draw_camera(rng: np.random.Generator) -> Camera:
    """Height 2–10 m, pitch 10–25°, roll ±5°, focal 600–2500 px, barrel k1 ≤ 0."""
    h, pitch, roll = rng.uniform(2, 10), rng.uniform(10, 25), rng.uniform(-5, 5)
    f = float(rng.uniform(600, 2500))
    radius = 0.5 * math.hypot(*IMAGE_SIZE)
    kappa = max(float(rng.uniform(*K1_RANGE)) * (radius / f) ** 2, KAPPA_MIN)
    return Camera(IMAGE_SIZE, centred_k(f, IMAGE_SIZE), GroundPose.from_mount(h, pitch, roll),
                  h, pitch, roll, kappa=kappa)


def _undistorter(fit: Any, camera: Camera) -> Any:
    k1 = getattr(fit, "k1", None)
    if not k1:
        return lambda px: px
    radius = camera.radius_px
    kappa = k1 * (radius / fit.focal_px) ** 2
    return lambda px: radial_undistort(px, (fit.cx, fit.cy), radius, kappa)


def _extrapolation(fit: Any, foot: np.ndarray, distance: float) -> float:
    """e of a person standing on the undistorted ``foot`` (2,) at ``distance`` m: 0 inside
    the region the fit's observations covered (`app.geometry.calibrated`)."""
    c = getattr(fit, "coverage", None) or {}
    if len(c) < 3:
        return 0.0
    coverage = Coverage(tuple(c["foot_u_px"]), tuple(c["foot_v_px"]), tuple(c["depth_m"]))
    return float(coverage.extrapolation(foot.reshape(1, 2), np.array([distance]),
                                        fit.focal_px)[0])


def measure_others(rng: np.random.Generator, camera: Camera, fit: Any, module: ModuleType,
                   count: int = OTHERS, strip: bool = False,
                   ) -> tuple[list[float], list[float], list[float], list[float]]:
    """(relative errors, z-scores, extrapolation e, z-scores without the extrapolation term)
    of ``count`` people's mean heights with the fitted camera: walking anywhere in view, or
    (``strip``) each crossing one strip of the ground (feet within STRIP_ROWS of the image
    height about a random row), where every view of them is as far outside (or inside) the
    covered region as their median one."""
    geometry = mount_geometry(camera.image_size, fit.K, fit.pose)
    undistort = _undistorter(fit, camera)
    inside_only = replace(fit, coverage={}) if is_dataclass(fit) and not isinstance(
        fit, type) else fit
    errors, z, extrapolation, z_plain = [], [], [], []
    for _ in range(count):
        rows = (1.0 / 3.0, 1.0)
        if strip:
            top = float(rng.uniform(1.0 / 3.0, 1.0 - STRIP_ROWS))
            rows = (top, top + STRIP_ROWS)
        true_h = float(rng.uniform(1.50, 1.95))
        try:
            walk = visible_walk(rng, camera, OTHER_VIEWS, true_h,
                                noise_px=float(rng.uniform(1, 2)), posture_m=POSTURE_M,
                                foot_rows=rows)
        except RuntimeError:
            if not strip:
                raise
            continue  # a strip the camera does not see whole people on
        foot, head = undistort(walk.foot_px), undistort(walk.head_px)
        est = estimate_heights_from_points(foot, head, geometry, method="vertical",
                                           sigma_px=0.0).height_m
        ok = np.isfinite(est)
        mean = float(np.mean(est[ok]))
        middle = foot[ok][np.argsort(foot[ok, 1])[ok.sum() // 2]]
        distance, sigma_cal = module.reference_sigma_m(fit, camera.image_size, middle,
                                                       height_m=mean)
        _, sigma_plain = module.reference_sigma_m(inside_only, camera.image_size, middle,
                                                  height_m=mean)
        scatter = float(np.std(est[ok], ddof=1)) / math.sqrt(ok.sum())
        errors.append(mean / true_h - 1.0)
        z.append((mean - true_h) / math.hypot(sigma_cal, scatter))
        z_plain.append((mean - true_h) / math.hypot(sigma_plain, scatter))
        extrapolation.append(_extrapolation(fit, middle, distance))
    return errors, z, extrapolation, z_plain


def _fit(module: ModuleType, walk: Any, camera: Camera, kwargs: dict[str, Any]) -> Any:
    try:
        return module.fit_walk(walk.head_px, walk.foot_px, camera.image_size, sigma_px=1.5,
                               **kwargs)
    except TypeError:  # a version without fit_k1 (or lines)
        kwargs = {k: v for k, v in kwargs.items() if k not in ("fit_k1", "lines")}
        return module.fit_walk(walk.head_px, walk.foot_px, camera.image_size, sigma_px=1.5,
                               **kwargs)


def _with_passers_by(rng: np.random.Generator, camera: Camera, walk: Walk, walker: float,
                     kwargs: dict[str, Any]) -> Walk:
    """The walk with PASSERS tracks of unknown height appended; kwargs get the per-row
    heights (NaN for the passers-by) and track labels."""
    heads, feet, heights = [walk.head_px], [walk.foot_px], [np.full(len(walk.foot_px), walker)]
    tracks = [np.zeros(len(walk.foot_px), dtype=np.int64)]
    for k in range(PASSERS):
        other = visible_walk(rng, camera, PASSER_VIEWS, float(rng.uniform(1.50, 1.95)),
                             noise_px=float(rng.uniform(1, 2)), outlier_share=0.2,
                             posture_m=POSTURE_M)
        heads.append(other.head_px)
        feet.append(other.foot_px)
        heights.append(np.full(PASSER_VIEWS, np.nan))
        tracks.append(np.full(PASSER_VIEWS, k + 1, dtype=np.int64))
    kwargs["height_m"] = np.concatenate(heights)
    kwargs["track"] = np.concatenate(tracks)
    return Walk(np.concatenate(heads), np.concatenate(feet), walk.height_m,
                np.zeros(sum(len(f) for f in feet), dtype=bool))


def run_trial(rng: np.random.Generator, mode: str, module: ModuleType) -> dict[str, Any]:
    while True:
        try:
            return _trial(rng, mode, module)
        except RuntimeError:  # a camera that never sees a person whole: draw another
            continue


def _trial(rng: np.random.Generator, mode: str, module: ModuleType) -> dict[str, Any]:
    camera = draw_camera(rng)
    n = int(rng.integers(10, 31))
    noise = float(rng.uniform(1, 2))
    if mode == "prior":
        heights = np.repeat(rng.uniform(1.62, 1.78, 3), -(-n // 3))[:n]
        walk = visible_walk(rng, camera, n, heights, noise_px=noise, outlier_share=0.2,
                            posture_m=POSTURE_M)
        track = np.repeat(np.arange(3), -(-n // 3))[:n]
        kwargs: dict[str, Any] = {"track": track, "focal_px": camera.focal_px, "fit_k1": True}
    else:
        walker = float(rng.uniform(1.60, 1.90))
        rows = PART_VIEW_ROWS if mode == "part view" else (1.0 / 3.0, 1.0)
        if mode.startswith("guide's walk"):
            walk = zigzag_walk(rng, camera, walker, views=GUIDE_VIEWS, legs=GUIDE_LEGS,
                               noise_px=noise, outlier_share=0.2, posture_m=POSTURE_M)
            n = len(walk.foot_px)
        else:
            walk = visible_walk(rng, camera, n, walker, noise_px=noise, outlier_share=0.2,
                                posture_m=POSTURE_M, foot_rows=rows)
        kwargs = {"height_m": walker, "fit_k1": True,
                  "focal_px": camera.focal_px if "known focal" in mode else None}
        # Drawn from the camera alone: the walks and the others stay those without.
        extra = np.random.default_rng(int(camera.height_m * 1e9) % 2**32)
        if mode.endswith("+ frame"):
            kwargs["lines"] = scene_edges(extra, camera, plumb=PLUMB_EDGES,
                                          ground=GROUND_LINES, noise_px=EDGE_NOISE_PX)
        if mode.endswith("+ passers-by"):
            walk = _with_passers_by(extra, camera, walk, walker, kwargs)
    start = time.perf_counter()
    try:
        fit = _fit(module, walk, camera, kwargs)
    except CalibrationError as exc:
        return {"refused": str(exc)}
    ms = (time.perf_counter() - start) * 1e3
    errors, z, extrapolation, z_plain = measure_others(rng, camera, fit, module)
    # Drawn apart from the trial's generator: the rows' other numbers stay as without.
    crossers = np.random.default_rng(int(camera.height_m * 1e9 + 1) % 2**32)
    strip_errors, strip_z, strip_e, strip_z_plain = measure_others(
        crossers, camera, fit, module, count=STRIP_PEOPLE, strip=True)
    k1 = getattr(fit, "k1", None)
    sigma_h = math.hypot(getattr(fit, "sigma", {}).get("height_m", math.nan),
                         getattr(fit, "model_sigma_rel", 0.0) * fit.height_m)
    return {
        "refused": None, "ms": ms, "n": n,
        "height_err": fit.height_m / camera.height_m - 1.0,
        "height_z": (fit.height_m - camera.height_m) / sigma_h if sigma_h > 0 else math.nan,
        "pitch_err": fit.pitch_deg - camera.pitch_deg,
        "k1_err": (0.0 if k1 is None else k1) - camera.k1,
        "others": errors, "z": z, "e": extrapolation, "z_plain": z_plain,
        "strip_others": strip_errors, "strip_z": strip_z, "strip_e": strip_e,
        "strip_z_plain": strip_z_plain,
    }


def _coverage_cells(ok: list[dict[str, Any]], prefix: str = "") -> list[str]:
    """Table cells: the others (``prefix`` "strip_": the strip crossers) inside and outside
    the covered region, within 1σ / 2σ."""
    if not ok or prefix + "e" not in ok[0]:
        return ["-"] * 6
    e = np.array([v for r in ok for v in r[prefix + "e"]])
    z = np.abs([v for r in ok for v in r[prefix + "z"]])
    z_plain = np.abs([v for r in ok for v in r[prefix + "z_plain"]])
    inside, outside = e <= 0, e > 0

    def within(values: np.ndarray) -> str:
        if not values.size:
            return "-"
        return f"{100 * np.mean(values <= 1):.0f} % / {100 * np.mean(values <= 2):.0f} %"

    spread = (f"{np.median(e[outside]):.2f} / {np.percentile(e[outside], 90):.2f}"
              if outside.any() else "-")
    return [f"{int(inside.sum())}", within(z[inside]),
            f"{int(outside.sum())} ({100 * np.mean(outside):.0f} %)", spread,
            within(z[outside]), within(z_plain[outside])]


def _load(path: Path) -> ModuleType:
    spec = importlib.util.spec_from_file_location("walk_baseline", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["walk_baseline"] = module
    spec.loader.exec_module(module)
    return module


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_walk", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=200)
    parser.add_argument("--quick", action="store_true", help="20 trials")
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--baseline", type=Path, metavar="WALK.py",
                        help="also run this walk module (another version) on the same scenes")
    args = parser.parse_args(argv)
    trials = 20 if args.quick else args.trials
    import app.calibration.walk as current

    versions: list[tuple[str, ModuleType]] = [("this", current)]
    if args.baseline is not None:
        versions.insert(0, ("baseline", _load(args.baseline)))
    rows = []
    coverage_rows = []
    strip_rows = []
    payload: dict[str, Any] = {"trials": trials, "seed": args.seed, "modes": {}}
    for name, module in versions:
        for mode in MODES:
            rng = np.random.default_rng(args.seed)
            results = [run_trial(rng, mode, module) for _ in range(trials)]
            ok = [r for r in results if r["refused"] is None]
            payload["modes"][f"{name}: {mode}"] = {"results": results}
            if not ok:
                rows.append([name, mode, f"0/{trials}"] + ["-"] * 10)
                continue
            h = np.abs([r["height_err"] for r in ok]) * 100
            p = np.abs([r["pitch_err"] for r in ok])
            k1 = np.abs([r["k1_err"] for r in ok])
            others = np.abs([e for r in ok for e in r["others"]]) * 100
            z = np.abs([e for r in ok for e in r["z"]])
            hz = np.abs([r.get("height_z", math.inf) for r in ok])
            rows.append([
                name, mode, f"{len(ok)}/{trials}",
                f"{np.median(h):.2f} / {np.percentile(h, 95):.2f}",
                f"{100 * np.mean(h <= 2):.0f} %",
                f"{100 * np.mean(hz <= 1):.0f} % / {100 * np.mean(hz <= 2):.0f} %",
                f"{np.median(p):.2f} / {np.percentile(p, 90):.2f}",
                f"{np.median(k1):.3f}",
                f"{np.mean(others):.2f} / {np.percentile(others, 90):.2f}",
                f"{100 * np.mean(others <= 2):.0f} %",
                f"{100 * np.mean(z <= 1):.0f} % / {100 * np.mean(z <= 2):.0f} %",
                f"{np.median([r['ms'] for r in ok]):.0f}",
            ])
            coverage_rows.append([name, mode, *_coverage_cells(ok)])
            strip_rows.append([name, mode, *_coverage_cells(ok, "strip_")])
            refusals: dict[str, int] = {}
            for r in results:
                if r["refused"] is not None:
                    key = r["refused"].split(";")[0].split("(")[0][:60]
                    refusals[key] = refusals.get(key, 0) + 1
            payload["modes"][f"{name}: {mode}"]["refusals"] = refusals
    print_table(
        f"walk calibration, {trials} random cameras per row: barrel k1 to −0.35, gait and "
        "posture 1.7 cm, pitch 10–25° (camera height |Δh| median / p95)",
        ["fit", "heights", "calibrated", "|Δh| %", "≤ 2 %", "h in 1σ / 2σ", "|Δpitch| ° med/p90",
         "|Δk1| med",
         "others |e| % mean/p90", "≤ 2 %", "others in 1σ / 2σ", "ms"], rows)
    print_table(
        "others inside / outside the region the calibration covered (e > 0: nearer, farther "
        "or beside every walker's foot), within their σ; 'no e' leaves out the "
        f"extrapolation term ({100 * EXTRAPOLATION_REL:.0f} % of a height per unit of e)",
        ["fit", "heights", "inside", "in 1σ / 2σ", "outside", "e median/p90",
         "in 1σ / 2σ", "no e: in 1σ / 2σ"], coverage_rows)
    print_table(
        f"{STRIP_PEOPLE} more people a trial, each crossing one strip of the ground (feet within "
        f"{100 * STRIP_ROWS:.0f} % of the image height), inside / outside the covered region",
        ["fit", "heights", "inside", "in 1σ / 2σ", "outside", "e median/p90",
         "in 1σ / 2σ", "no e: in 1σ / 2σ"], strip_rows)
    for mode, data in payload["modes"].items():
        for reason, count in data.get("refusals", {}).items():
            print(f"  refused ({mode}): {count} × {reason}")
    write_json("walk", payload)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

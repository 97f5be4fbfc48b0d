"""HE-Net throughput: the vectorised estimate_heights against a per-box loop.

The loop does the same maths one box at a time, as the authors' code does: undistort the
foot and the head with one cv2.undistortPoints call each (same convergence criteria),
matrix products per box, the ROI test (cv2.pointPolygonTest), the height. Two cases: the
shipped mohe-paper-00 profile (the paper's strong plumb_bob lens, free homography, method
mohe) and kitti (no distortion, mount, method vertical). ``+ sigma`` adds height_sigma_m;
``undistort us`` is the single cv2.undistortPoints call on all 2N points inside
estimate_heights, a floor no vectorisation of the rest removes.

    python -m bench.bench_henet [--quick]

Prints a table and writes bench/results/henet.json.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from app.camera.store import load_profile
from app.core.choices import MethodChoice
from app.geometry.camera import CameraGeometry
from app.geometry.henet import estimate_heights
from bench._common import print_table, write_json

REPO = Path(__file__).resolve().parents[1]
SIZES = (1, 10, 100, 1000)
_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


def random_boxes(n: int, size: tuple[int, int], seed: int = 0) -> npt.NDArray[np.float64]:
    """(n, 4) boxes with feet in the lower half of the frame, 20-300 px tall."""
    rng = np.random.default_rng(seed)
    w, h = size
    foot_v = rng.uniform(0.55 * h, h - 1, n)
    height = rng.uniform(20, 300, n)
    u = rng.uniform(0.05 * w, 0.95 * w, n)
    half = rng.uniform(5, 60, n)
    return np.column_stack([u - half, foot_v - height, u + half, foot_v])


def _undistort_one(u: float, v: float, g: CameraGeometry) -> npt.NDArray[np.float64]:
    if g.distortion_model == "none":
        return np.array([u, v])
    out = cv2.undistortPoints(np.array([[[u, v]]]), g.K, g.distortion, P=g.K, criteria=_CRITERIA)
    return np.asarray(out, dtype=np.float64).reshape(2)


def _in_roi(point: npt.NDArray[np.float64], roi: npt.NDArray[np.float32] | None) -> bool:
    return roi is None or cv2.pointPolygonTest(roi, (float(point[0]), float(point[1])), False) > 0


def loop_mohe(boxes: npt.NDArray[np.float64], g: CameraGeometry) -> list[float]:
    """The paper's maths and the ROI test, one box at a time."""
    K_inv = np.linalg.inv(g.K)
    roi = None if g.roi is None else g.roi.astype(np.float32).reshape(-1, 1, 2)
    # The sign of w in front of the camera (H is defined up to scale).
    sign = np.sign(np.sum(g.ray_to_ground * (g.homography @ g.K)))
    heights = []
    for x1, y1, x2, y2 in boxes:
        u = 0.5 * (x1 + x2)
        foot, head = _undistort_one(u, y2, g), _undistort_one(u, y1, g)
        _, y_fwd, w = g.homography @ np.array([foot[0], foot[1], 1.0])
        z = y_fwd / w + g.camera_position[1]
        p_foot = z * (K_inv @ np.array([foot[0], foot[1], 1.0]))
        p_head = z * (K_inv @ np.array([head[0], head[1], 1.0]))
        height = p_foot[1] - p_head[1]
        ok = _in_roi(foot, roi) and w * sign > 0 and z > 0 and height >= 0
        heights.append(float(height) if ok else float("nan"))
    return heights


def loop_vertical(boxes: npt.NDArray[np.float64], g: CameraGeometry) -> list[float]:
    """The vertical method and the ROI test, one box at a time."""
    assert g.pose is not None
    K_inv, up, h = np.linalg.inv(g.K), g.pose.up, g.pose.height_m
    roi = None if g.roi is None else g.roi.astype(np.float32).reshape(-1, 1, 2)
    heights = []
    for x1, y1, x2, y2 in boxes:
        u = 0.5 * (x1 + x2)
        foot, head = _undistort_one(u, y2, g), _undistort_one(u, y1, g)
        r_foot = K_inv @ np.array([foot[0], foot[1], 1.0])
        r_head = K_inv @ np.array([head[0], head[1], 1.0])
        down = r_foot @ up
        if down >= 0 or not _in_roi(foot, roi):
            heights.append(float("nan"))
            continue
        x_foot = (-h / down) * r_foot
        b = r_head @ up
        s_head = (r_head @ x_foot + b * h) / (r_head @ r_head - b * b)
        height = b * s_head + h
        heights.append(float(height) if s_head > 0 and height >= 0 else float("nan"))
    return heights


def seconds_per_call(funcs: list[Callable[[], object]], budget_s: float) -> list[float]:
    """Best time per call of each function over 7 rounds, the functions interleaved within
    each round so that load from other processes hits them alike."""
    reps = []
    for func in funcs:
        start = time.perf_counter()
        func()
        once = max(time.perf_counter() - start, 1e-7)
        reps.append(max(1, int(budget_s / 7 / len(funcs) / once)))
    best = [float("inf")] * len(funcs)
    for _ in range(7):
        for i, func in enumerate(funcs):
            t0 = time.perf_counter()
            for _ in range(reps[i]):
                func()
            best[i] = min(best[i], (time.perf_counter() - t0) / reps[i])
    return best


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; returns 0."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short timing budget")
    args = parser.parse_args(argv)
    budget = 0.3 if args.quick else 2.0

    Loop = Callable[[npt.NDArray[np.float64], CameraGeometry], list[float]]
    cases: list[tuple[str, MethodChoice, Loop]] = [
        ("mohe-paper-00", "mohe", loop_mohe),
        ("kitti", "vertical", loop_vertical),
    ]
    results = []
    for name, method, loop in cases:
        g = load_profile(REPO / "calibrations" / f"{name}.json").geometry()
        rows = []
        for n in SIZES:
            boxes = random_boxes(n, g.image_size)
            points = np.concatenate([boxes[:, [0, 3]], boxes[:, [0, 1]]])
            # The two must agree before their speeds are compared.
            vec = estimate_heights(boxes, g, method=method, sigma_px=0).height_m
            np.testing.assert_allclose(vec, loop(boxes, g), rtol=1e-9, equal_nan=True)
            t_vec, t_sigma, t_loop, t_undist = seconds_per_call(
                [
                    partial(estimate_heights, boxes, g, method=method, sigma_px=0.0),
                    partial(estimate_heights, boxes, g, method=method, sigma_px=1.0),
                    partial(loop, boxes, g),
                    partial(g.undistort, points),
                ],
                budget / len(SIZES),
            )
            row = {
                "profile": name, "method": method, "n": n,
                "vectorised_boxes_per_s": n / t_vec, "with_sigma_boxes_per_s": n / t_sigma,
                "per_box_loop_boxes_per_s": n / t_loop, "speedup": t_loop / t_vec,
                "undistort_only_us": t_undist * 1e6,
                "vectorised_us": t_vec * 1e6, "per_box_loop_us": t_loop * 1e6,
            }
            results.append(row)
            rows.append([n, n / t_vec, n / t_sigma, n / t_loop, t_loop / t_vec,
                         t_vec * 1e6, t_undist * 1e6])
        print_table(
            f"HE-Net on {name} ({g.distortion_model} lens, method {method}), boxes/s; best of 7",
            ["N", "vectorised", "+ sigma", "per-box loop", "speedup x", "call us",
             "of it undistort us"],
            rows,
        )
    path = write_json("henet", {"quick": args.quick, "results": results})
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

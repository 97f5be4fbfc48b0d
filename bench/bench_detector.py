"""Detector latency per frame: fixed 416, native and tiles on a 1280x720 and a 1242x375 frame.

Prints median and p90 per stage (preprocess, session run, postprocess) and in total, and
writes bench/results/detector.json. Frames are real photographs: scikit-image's astronaut
resized to 1280x720, and the first KITTI frame from ../shared when present (else the
astronaut resized to 1242x375).

    python -m bench.bench_detector [--quick] [--model PATH] [--threads N]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt
import onnxruntime as ort

from app.core.choices import INPUT_MODES
from app.core.config import Settings
from app.detection.detector import Detector

REPO = Path(__file__).resolve().parents[1]
#: ``guided`` needs a camera's band (without one it runs the whole-frame pass alone):
#: bench_realtime measures it with the bench camera, through the service.
CAMERA_FREE_MODES = tuple(m for m in INPUT_MODES if m != "guided")
KITTI_FRAME = REPO.parent / "shared" / "data" / "kitti" / "object" / "image_2" / "000000.png"
RESULTS = REPO / "bench" / "results" / "detector.json"
STAGES = ("preprocess", "inference", "postprocess")


def frames() -> dict[str, tuple[npt.NDArray[np.uint8], str]]:
    """name -> (BGR frame, where it comes from)."""
    from skimage import data as skdata

    rgb = np.asarray(skdata.astronaut(), np.uint8)  # type: ignore[no-untyped-call]
    astronaut = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)

    def resized(w: int, h: int) -> npt.NDArray[np.uint8]:
        return np.asarray(cv2.resize(astronaut, (w, h)), np.uint8)

    out = {"1280x720": (resized(1280, 720), "skimage astronaut, resized")}
    kitti = cv2.imread(str(KITTI_FRAME)) if KITTI_FRAME.is_file() else None
    # cv2.imread gives None for an unreadable file; then the resized photo stands in.
    if kitti is not None and kitti.shape[:2] == (375, 1242):
        out["1242x375"] = (np.asarray(kitti, np.uint8), f"KITTI {KITTI_FRAME.name}")
    else:
        out["1242x375"] = (resized(1242, 375), "skimage astronaut, resized")
    return out


def measure(
    detector: Detector, image: npt.NDArray[np.uint8], mode: str, iterations: int
) -> dict[str, dict[str, float]]:
    """Median and p90 ms per stage and in total, after two warm-up frames."""
    for _ in range(2):
        detector.detect(image, input_mode=mode)
    rows = []
    boxes = 0
    for _ in range(iterations):
        out = detector.detect(image, input_mode=mode)
        rows.append([out.timings_ms[s] for s in STAGES])
        boxes = len(out.detections)
    ms = np.array(rows)
    ms = np.column_stack([ms, ms.sum(axis=1)])
    result = {
        name: {
            "median_ms": float(np.median(ms[:, k])),
            "p90_ms": float(np.percentile(ms[:, k], 90)),
        }
        for k, name in enumerate((*STAGES, "total"))
    }
    result["boxes"] = {"count": float(boxes)}
    return result


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark; returns the exit code."""
    parser = argparse.ArgumentParser(prog="python -m bench.bench_detector", description=__doc__)
    parser.add_argument("--quick", action="store_true", help="5 frames per cell instead of 30")
    parser.add_argument("--model", type=Path, default=Settings().model)
    parser.add_argument("--threads", type=int, default=None, help="ONNX Runtime intra-op threads")
    args = parser.parse_args(argv)
    if not args.model.is_file():
        print(f"no model at {args.model}: run `mohe models fetch` first")
        return 1
    iterations = 5 if args.quick else 30
    detector = Detector.from_path(args.model, intra_op_threads=args.threads)
    results: dict[str, dict[str, object]] = {}
    header = (
        f"{'frame':9s} {'mode':7s} {'input':>14s} | "
        + " | ".join(f"{s[:10]:>10s} med/p90" for s in (*STAGES, "total"))
        + " | boxes"
    )
    print(f"detector {detector.info.name} ({detector.info.layout}), {iterations} frames per row, "
          f"ms per frame; {os.cpu_count()} CPUs, onnxruntime {ort.__version__}")
    print(header)
    print("-" * len(header))
    print("(guided needs a camera: see bench_realtime)")
    for name, (image, source) in frames().items():
        modes: dict[str, dict[str, dict[str, float]]] = {}
        for mode in CAMERA_FREE_MODES:
            r = measure(detector, image, mode, iterations)
            modes[mode] = r
            cells = " | ".join(
                f"{r[s]['median_ms']:7.1f} /{r[s]['p90_ms']:6.1f}" for s in (*STAGES, "total")
            )
            print(f"{name:9s} {mode:7s} {_input_shape(detector, image, mode):>14s} | {cells} | "
                  f"{int(r['boxes']['count']):5d}")
        results[name] = {"source": source, "shape": list(image.shape), "modes": modes}
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({
        "model": detector.info.path,
        "iterations": iterations,
        "cpus": os.cpu_count(),
        "intra_op_threads": args.threads,
        "onnxruntime": ort.__version__,
        "machine": platform.processor() or platform.machine(),
        "frames": results,
    }, indent=2), encoding="utf-8")
    print(f"wrote {RESULTS.relative_to(REPO)}")
    return 0


def _input_shape(detector: Detector, image: npt.NDArray[np.uint8], mode: str) -> str:
    """What went into session.run, as BxHxW."""
    h, w = image.shape[:2]
    size, stride = detector.info.input_size, detector.info.stride
    if mode == "fixed":
        return f"1x{size}x{size}"
    if mode == "native":
        return f"1x{-(-h // stride) * stride}x{-(-w // stride) * stride}"
    return f"{detector.tile_batch(w, h)}x{size}x{size}"


if __name__ == "__main__":
    raise SystemExit(main())

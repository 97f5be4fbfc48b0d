"""INT8 NanoDet-m: ONNX Runtime static quantisation, QDQ and per-channel, on rendered frames.

``mohe models fetch`` (``make model``) writes ``nanodet-m-int8.onnx`` beside the fp32
``nanodet-m.onnx`` (which stays) with its own sidecar naming the fp32 file it came from;
the service serves the INT8 model by default.

How it is made:

1. calibration frames the project renders itself (``app.evaluation.scene``: a 1280x720
   camera over textured ground, a person at 5 to 30 m, two mounts), fed through the
   detector's own pre-processing in ``tiles`` and ``fixed`` modes, so the calibration sees
   exactly the tensors the service runs (native-resolution tiles and the whole frame shrunk);
2. ``quant_pre_process`` (ONNX shape inference and graph clean-up), then ``quantize_static``:
   QDQ format, per-channel int8 weights, uint8 activations, min-max ranges, **Conv nodes
   only**. Measured on the KITTI dev split: quantising every op kind (Pad, LeakyRelu,
   Resize, Concat, Sigmoid as well) found nothing at all (scores flattened to "banana");
   Conv-only kept recall and the height error (see README, "INT8").

Needs the ``onnx`` package (a dev dependency) at provisioning time only; serving needs
ONNX Runtime alone.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from app.detection.provision import sha256_file, sidecar_path

FloatArray = npt.NDArray[np.float32]
UInt8Image = npt.NDArray[np.uint8]
Log = Callable[[str], None]

#: The INT8 model beside the embedded fp32 one; what the service serves by default.
INT8_MODEL_PATH = Path("models/nanodet-m/nanodet-m-int8.onnx")
#: Person distances (m) and camera mounts (height m, pitch deg) of the calibration frames.
CALIBRATION_DISTANCES_M = (5.0, 8.0, 12.0, 20.0, 30.0)
CALIBRATION_MOUNTS = ((1.5, 4.0), (1.65, 0.0))


def int8_path(fp32_path: Path) -> Path:
    """Where the INT8 model of ``fp32_path`` lives: ``<stem>-int8.onnx`` beside it."""
    return fp32_path.with_name(fp32_path.stem + "-int8.onnx")


def calibration_frames() -> list[UInt8Image]:
    """(720, 1280, 3) uint8 BGR frames rendered by the project: every mount x distance."""
    from app.evaluation.scene import render_frame
    from app.geometry.profile import CameraProfile

    frames = []
    for height_m, pitch_deg in CALIBRATION_MOUNTS:
        profile = CameraProfile.model_validate({
            "id": "calibration",
            "image_size": [1280, 720],
            "intrinsics": {"fx": 1000.0, "fy": 1000.0, "cx": 640.0, "cy": 360.0},
            "ground": {"mount": {"height_m": height_m, "pitch_deg": pitch_deg}},
        })
        frames += [render_frame(profile, distance_m=d) for d in CALIBRATION_DISTANCES_M]
    return frames


def calibration_tensors(fp32_path: Path, frames: Sequence[UInt8Image]) -> list[FloatArray]:
    """The (1, 3, H, W) float32 inputs the detector builds for each frame in ``tiles`` and
    ``fixed`` modes (its own resize, padding and normalisation), one tensor per image."""
    from app.detection.detector import Detector

    detector = Detector.from_path(fp32_path)
    tensors: list[FloatArray] = []
    for frame in frames:
        for mode in ("tiles", "fixed"):
            job = detector.prepare(frame, input_mode=mode)
            tensors += [t[k : k + 1].copy() for t in (i.tensor for i in job.inputs)
                        for k in range(t.shape[0])]
    return tensors


class _Reader:
    """ONNX Runtime's CalibrationDataReader protocol over a list of input tensors."""

    def __init__(self, input_name: str, tensors: Sequence[FloatArray]) -> None:
        self._name = input_name
        self._items: Iterator[FloatArray] = iter(tensors)

    def get_next(self) -> dict[str, FloatArray] | None:
        item = next(self._items, None)
        return None if item is None else {self._name: item}


def quantize_int8(fp32_path: Path, out_path: Path, tensors: Sequence[FloatArray]) -> None:
    """Static INT8 quantisation of ``fp32_path`` to ``out_path`` (see the module docstring),
    calibrated on ``tensors``; written atomically."""
    import onnxruntime as ort
    from onnxruntime.quantization import (
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    input_name = ort.InferenceSession(
        str(fp32_path), providers=["CPUExecutionProvider"]
    ).get_inputs()[0].name
    with tempfile.TemporaryDirectory(prefix="mohe-int8-") as tmp:
        prepared = Path(tmp) / "prepared.onnx"
        quant_pre_process(str(fp32_path), str(prepared), skip_symbolic_shape=True)
        partial = Path(tmp) / "int8.onnx"
        # Calibration ranges of constant tensors are empty (scale 0): ONNX Runtime divides by
        # them and handles the result, but numpy would print a warning per tensor.
        with np.errstate(divide="ignore", invalid="ignore"):
            quantize_static(
                str(prepared), str(partial), _Reader(input_name, tensors),
                quant_format=QuantFormat.QDQ,
                per_channel=True,
                activation_type=QuantType.QUInt8,
                weight_type=QuantType.QInt8,
                calibrate_method=CalibrationMethod.MinMax,
                op_types_to_quantize=["Conv"],
            )
        out_path.parent.mkdir(parents=True, exist_ok=True)
        staged = out_path.with_suffix(".onnx.part")
        staged.write_bytes(partial.read_bytes())
        os.replace(staged, out_path)


def is_current(fp32_path: Path, out_path: Path) -> bool:
    """The INT8 model exists, matches its sidecar and was made from this very fp32 file."""
    side = sidecar_path(out_path)
    if not (out_path.is_file() and side.is_file()):
        return False
    try:
        meta: dict[str, Any] = json.loads(side.read_text(encoding="utf-8"))
        return bool(meta["model"]["sha256"] == sha256_file(out_path)
                    and meta["source"]["sha256"] == sha256_file(fp32_path))
    except (OSError, ValueError, KeyError, TypeError):
        return False


def ensure_int8_model(fp32_path: Path, log: Log) -> Path | None:
    """Make sure ``int8_path(fp32_path)`` is the INT8 model of ``fp32_path``; returns it, or
    None (with a line saying why) when the ``onnx`` package needed to make it is missing."""
    out_path = int8_path(fp32_path)
    if is_current(fp32_path, out_path):
        log(f"model {out_path} is up to date (made from {fp32_path.name})")
        return out_path
    try:
        import onnx  # noqa: F401  (quant_pre_process and quantize_static need it)
    except ImportError:
        log(f"skipped {out_path.name}: INT8 quantisation needs the onnx package "
            "(pip install onnx, or install mohe with its dev extras)")
        return None
    log(f"[int8] rendering calibration frames and quantising {fp32_path.name}")
    frames = calibration_frames()
    tensors = calibration_tensors(fp32_path, frames)
    quantize_int8(fp32_path, out_path, tensors)
    side = sidecar_path(out_path)
    fp32_meta: dict[str, Any] = json.loads(sidecar_path(fp32_path).read_text(encoding="utf-8")) \
        if sidecar_path(fp32_path).is_file() else {}
    sidecar = {
        "model": {
            "name": out_path.stem,
            "file": out_path.name,
            "sha256": sha256_file(out_path),
            "layout": "nanodet",
            "quantization": "onnxruntime quantize_static: QDQ, per-channel QInt8 weights, "
            "QUInt8 activations, MinMax calibration, Conv nodes only",
        },
        "source": {
            **{k: v for k, v in fp32_meta.get("source", {}).items()
               if k in ("package", "version", "integrity")},
            "file": fp32_path.name,
            "sha256": sha256_file(fp32_path),
        },
        "licences": fp32_meta.get("licences"),
        "calibration": {
            "frames": len(frames),
            "tensors": len(tensors),
            "what": "app.evaluation.scene renders, 1280x720: a person at "
            f"{', '.join(f'{d:g}' for d in CALIBRATION_DISTANCES_M)} m for camera mounts "
            f"(height m, pitch deg) {list(CALIBRATION_MOUNTS)}; the detector's tiles and "
            "fixed-mode inputs",
        },
        "class_names": fp32_meta.get("class_names"),
    }
    staged = side.with_suffix(".json.part")
    staged.write_text(json.dumps(sidecar, indent=2), encoding="utf-8")
    os.replace(staged, side)
    log(f"wrote {out_path} and {side.name}")
    return out_path


def ensure_served_model(home: Path, log: Log) -> Path:
    """The model the service serves by default under ``home``: the embedded fp32 NanoDet-m
    provisioned (``ensure_default_model``), then its INT8 copy; the fp32 model when the
    INT8 one cannot be made here (no ``onnx`` package)."""
    from app.detection.provision import DEFAULT_MODEL_PATH, ensure_default_model

    fp32 = ensure_default_model(home / DEFAULT_MODEL_PATH, log=log)
    return ensure_int8_model(fp32, log) or fp32

"""INT8 NanoDet-m: ONNX Runtime static quantisation, QDQ and per-channel, on rendered frames.

``mohe models fetch`` (``make model``) writes ``nanodet-m-int8.onnx`` beside the fp32
``nanodet-m.onnx`` (which stays) with its own sidecar naming the fp32 file it came from;
the service serves the INT8 model by default.

How it is made:

1. calibration frames the project renders itself (``app.camera.scene``: a 1280x720
   camera over textured ground, a person at 5 to 30 m, two mounts), fed through the
   detector's own pre-processing in ``tiles`` and ``fixed`` modes (native-resolution tiles
   and the whole frame shrunk), with the shrink pinned to one INTER_AREA resize (the service
   shrinks by exact halvings first; the two differ by a grey level or so per pixel);
2. ``quant_pre_process`` (ONNX shape inference and graph clean-up; it folds the zero
   padding in front of each convolution into the convolution), then the ``-inf`` padding in
   front of the max-pool folded into the pool's own ``pads`` (the same values, one fp32
   pass over the largest activation fewer, and the pool stays between quantised tensors);
3. ``quantize_static``: QDQ format, per-channel int8 weights, uint8 activations, min-max
   ranges, **Conv and Concat nodes**; then each quantise step that only feeds a Concat
   takes the Concat's output scale (``share_concat_scales``), so a value is rounded once
   on its way into the next convolution, as with Conv nodes alone. ONNX Runtime then runs
   each convolution, its LeakyReLU and the ShuffleNet concatenation as QLinearConv,
   QLinearLeakyRelu and QLinearConcat on uint8 tensors, without the dequantise / fp32 op
   / quantise round trips between them: about 23 % less session time than Conv nodes
   alone (one thread, the guided inputs of a 1280x720 frame), and the same boxes on the
   KITTI dev split (recall, height error and false objects per frame unchanged). The FPN
   (Add, Resize) and the head (Split, Sigmoid, Reshape, Transpose) stay fp32, so the
   outputs are fp32. Measured and not taken: Concat without shared scales (two
   roundings: car MAE 5.1 -> 5.3 %, false objects 2.3 -> 2.7 per frame); LeakyRelu, Add
   and Resize as well (MAE up to 5.7 %, no faster); QOperator format (as fast, loses a
   KITTI object); symmetric int8 activations (twice as slow); every op kind, Sigmoid
   too (finds nothing, scores flattened).

What decides the model is written down: ``CALIBRATION_RECIPE`` (frames, modes, shrink,
quantisation options) and the SHA-256 of the calibration tensors go into the sidecar. An
INT8 model whose recipe differs from the code's is stale and is made again by
``mohe models fetch``, which also renders the calibration tensors anew and compares their
digest, so a change anywhere upstream (the renderer, the pre-processing, OpenCV) that moves
one calibration value is caught too. Why so strict: MinMax ranges follow the extreme
values, and a recalibration on inputs one grey level apart measured KITTI cars at 5.7 %
instead of 5.1 %.

Needs the ``onnx`` package (mohe's ``int8`` extra: in the dev venv and the image) at
provisioning time only; serving needs ONNX Runtime alone. The calibration frames need OpenCV
and numpy only (the renderer ships its person image), so the image's model stage, which has
no dev packages, makes the INT8 model too.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from app.core.digest import sha256_file
from app.core.paths import DEFAULT_MODEL_PATH
from app.core.types import F32, U8
from app.models.provision import sidecar_path

Log = Callable[[str], None]

#: The INT8 model beside the embedded fp32 one; what the service serves by default.
#: Person distances (m) and camera mounts (height m, pitch deg) of the calibration frames.
CALIBRATION_DISTANCES_M = (5.0, 8.0, 12.0, 20.0, 30.0)
CALIBRATION_MOUNTS = ((1.5, 4.0), (1.65, 0.0))
#: Detector input modes whose inputs calibrate, and the shrink they are made with.
CALIBRATION_MODES = ("tiles", "fixed")
CALIBRATION_SHRINK = "area"
#: Operator kinds ``quantize_static`` quantises; everything else stays fp32.
QUANTIZED_OPS = ("Conv", "Concat")
QUANTIZATION = ("onnxruntime quantize_static: QDQ, per-channel QInt8 weights, QUInt8 "
                "activations, MinMax calibration, Conv and Concat nodes, a Concat's "
                "own inputs on its output scale, max-pool padding folded into the pool, "
                "initializers no node reads removed")
#: Everything that decides the INT8 model besides the fp32 file; kept in the sidecar (JSON
#: types, so a stored copy compares equal). Change it and existing INT8 models are stale.
CALIBRATION_RECIPE: dict[str, Any] = {
    "frames": "app.camera.scene.render_frame, 1280x720, fx = fy = 1000 px, "
    "one person per frame",
    "distances_m": list(CALIBRATION_DISTANCES_M),
    "mounts_height_m_pitch_deg": [list(m) for m in CALIBRATION_MOUNTS],
    "modes": list(CALIBRATION_MODES),
    "shrink": CALIBRATION_SHRINK,
    "quantization": QUANTIZATION,
}


def int8_path(fp32_path: Path) -> Path:
    """Where the INT8 model of ``fp32_path`` lives: ``<stem>-int8.onnx`` beside it."""
    return fp32_path.with_name(fp32_path.stem + "-int8.onnx")


def calibration_frames() -> list[U8]:
    """(720, 1280, 3) uint8 BGR frames rendered by the project: every mount x distance."""
    from app.camera.profile import CameraProfile
    from app.camera.scene import render_frame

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


def calibration_tensors(fp32_path: Path, frames: Sequence[U8]) -> list[F32]:
    """The (1, 3, H, W) float32 inputs the detector builds for each frame in
    ``CALIBRATION_MODES`` (its own resize, padding and normalisation, the shrink pinned to
    ``CALIBRATION_SHRINK``), one tensor per image."""
    from app.detection.detector import Detector

    detector = Detector.from_path(fp32_path, shrink=CALIBRATION_SHRINK)
    tensors: list[F32] = []
    for frame in frames:
        for mode in CALIBRATION_MODES:
            job = detector.prepare(frame, input_mode=mode)
            tensors += [t[k : k + 1].copy() for t in (i.tensor for i in job.inputs)
                        for k in range(t.shape[0])]
    return tensors


def tensors_sha256(tensors: Sequence[F32]) -> str:
    """SHA-256 over the calibration tensors in order: each one's shape, then its bytes."""
    digest = hashlib.sha256()
    for tensor in tensors:
        digest.update(repr(tuple(tensor.shape)).encode("ascii"))
        digest.update(np.ascontiguousarray(tensor, np.float32).tobytes())
    return digest.hexdigest()


class _Reader:
    """ONNX Runtime's CalibrationDataReader protocol over a list of input tensors."""

    def __init__(self, input_name: str, tensors: Sequence[F32]) -> None:
        self._name = input_name
        self._items: Iterator[F32] = iter(tensors)

    def get_next(self) -> dict[str, F32] | None:
        item = next(self._items, None)
        return None if item is None else {self._name: item}


def quantize_int8(fp32_path: Path, out_path: Path, tensors: Sequence[F32]) -> None:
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
        fold_pool_padding(prepared)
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
                op_types_to_quantize=list(QUANTIZED_OPS),
            )
        share_concat_scales(partial)
        out_path.parent.mkdir(parents=True, exist_ok=True)
        staged = out_path.with_suffix(".onnx.part")
        staged.write_bytes(partial.read_bytes())
        os.replace(staged, out_path)


def fold_pool_padding(path: Path) -> int:
    """Fold each constant ``-inf`` Pad that feeds only a MaxPool into the pool's ``pads``, in
    the ONNX file at ``path`` (rewritten in place); returns how many were folded.

    MaxPool pads with ``-inf`` itself, so the output is the same; what goes is one fp32 pass
    over the tensor, and a Pad that would sit between quantised tensors. A Pad over the
    batch or channel axes, of another value or mode, or read by other nodes stays."""
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(path))
    graph = model.graph
    constants = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    producer, readers = _links(graph)
    folded = []
    for pool in graph.node:
        pad = producer.get(pool.input[0]) if pool.op_type == "MaxPool" else None
        if pad is None or pad.op_type != "Pad" or len(readers[pad.output[0]]) != 1:
            continue
        attrs = {a.name: onnx.helper.get_attribute_value(a) for a in pool.attribute}
        if attrs.get("auto_pad", b"NOTSET") != b"NOTSET" or any(attrs.get("pads", ())):
            continue
        mode = next((a.s for a in pad.attribute if a.name == "mode"), b"constant")
        names = [*pad.input, "", ""]
        if mode != b"constant" or names[1] not in constants or names[2] not in constants:
            continue
        pads = constants[names[1]].astype(np.int64).ravel().tolist()
        value = constants[names[2]].ravel()
        if len(pads) != 8 or any(pads[i] for i in (0, 1, 4, 5)) or value.size != 1 \
                or not np.isneginf(value[0]) or min(pads) < 0:
            continue
        kept = [a for a in pool.attribute if a.name != "pads"]
        del pool.attribute[:]
        pool.attribute.extend([*kept, onnx.helper.make_attribute(
            "pads", [pads[2], pads[3], pads[6], pads[7]])])
        pool.input[0] = pad.input[0]
        folded.append(pad)
    for pad in folded:
        graph.node.remove(pad)
    if folded:
        _drop_unread_initializers(graph)  # the pads' own constants
        onnx.save(model, str(path))
    return len(folded)


def _links(graph: Any) -> tuple[dict[str, Any], dict[str, list[Any]]]:
    """An ONNX ``graph``'s node producing each tensor, and the nodes reading each."""
    producer = {out: node for node in graph.node for out in node.output}
    readers: dict[str, list[Any]] = {}
    for node in graph.node:
        for name in node.input:
            readers.setdefault(name, []).append(node)
    return producer, readers


def _drop_unread_initializers(graph: Any) -> int:
    """Remove the initializers of an ONNX ``graph`` that no node reads and no output names
    (ONNX Runtime warns of each one whenever it loads the model); returns how many."""
    read = {name for node in graph.node for name in node.input}
    read |= {out.name for out in graph.output}
    unread = [init for init in graph.initializer if init.name not in read]
    for init in unread:
        graph.initializer.remove(init)
    return len(unread)


def share_concat_scales(path: Path) -> int:
    """Give each quantise / dequantise pair that only feeds a Concat the scale and zero point
    of the Concat's output, in the QDQ model at ``path`` (rewritten in place); returns how
    many inputs now share their Concat's scale.

    Quantising Concat puts a quantise step on each fp32 input (a LeakyReLU's output) with
    that input's own min-max range, and the Concat's output is quantised again with the
    range over all inputs: two roundings where Conv-only quantisation had one. On the
    output's scale (its range covers every input's) the first rounding is the only one,
    the values are those of quantising after the Concat, and ONNX Runtime's QLinearConcat
    copies the bytes. An input tensor other nodes read keeps its own scale."""
    import onnx

    model = onnx.load(str(path))
    graph = model.graph
    producer, readers = _links(graph)
    shared = 0
    for concat in (n for n in graph.node if n.op_type == "Concat"):
        after = readers.get(concat.output[0], [])
        if len(after) != 1 or after[0].op_type != "QuantizeLinear" or len(after[0].input) < 3:
            continue
        scale, zero_point = after[0].input[1], after[0].input[2]
        for name in concat.input:
            dq = producer.get(name)
            q = producer.get(dq.input[0]) if dq is not None and dq.op_type == \
                "DequantizeLinear" else None
            if dq is None or q is None or q.op_type != "QuantizeLinear" \
                    or len(q.input) < 3 or len(dq.input) < 3:
                continue
            if readers.get(q.output[0]) != [dq] or readers.get(dq.output[0]) != [concat]:
                continue
            q.input[1] = dq.input[1] = scale
            q.input[2] = dq.input[2] = zero_point
            shared += 1
    # The inputs' own scales are read by no node now.
    if _drop_unread_initializers(graph) or shared:
        onnx.save(model, str(path))
    return shared


def stale_reason(fp32_path: Path, out_path: Path, digest: str | None = None) -> str | None:
    """Why ``out_path`` is not the INT8 model of ``fp32_path`` under today's recipe, or None
    when it is: the file or its sidecar missing or unreadable, a model that does not match
    its sidecar, another fp32 source, another ``CALIBRATION_RECIPE``, or (when ``digest`` is
    given) calibration tensors other than those of ``digest``."""
    side = sidecar_path(out_path)
    if not (out_path.is_file() and side.is_file()):
        return "not made yet"
    try:
        meta: dict[str, Any] = json.loads(side.read_text(encoding="utf-8"))
        if meta["model"]["sha256"] != sha256_file(out_path):
            return "the model does not match its sidecar"
        if meta["source"]["sha256"] != sha256_file(fp32_path):
            return f"made from another {fp32_path.name}"
        calibration = meta["calibration"]
        if calibration.get("recipe") != CALIBRATION_RECIPE:
            return "made under another calibration recipe"
        if digest is not None and calibration.get("tensors_sha256") != digest:
            return "its calibration tensors differ from the ones rendered now"
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return "its sidecar is unreadable"
    return None


def ensure_int8_model(fp32_path: Path, log: Log, *, verify_inputs: bool = False) -> Path | None:
    """Make sure ``int8_path(fp32_path)`` is the INT8 model of ``fp32_path``; returns it, or
    None (with a line saying why) when the ``onnx`` package needed to make it is missing.

    verify_inputs: also render the calibration tensors (about 2.5 s) and compare their
    digest with the sidecar's (``mohe models fetch`` does; serving and ``mohe eval`` take
    the cheap check)."""
    out_path = int8_path(fp32_path)
    tensors: list[F32] | None = None
    digest = None
    if verify_inputs and out_path.is_file():
        tensors = calibration_tensors(fp32_path, calibration_frames())
        digest = tensors_sha256(tensors)
    reason = stale_reason(fp32_path, out_path, digest)
    if reason is None:
        log(f"model {out_path} is up to date (made from {fp32_path.name})")
        return out_path
    try:
        import onnx  # noqa: F401  (quant_pre_process and quantize_static need it)
    except ImportError:
        log(f"skipped {out_path.name}: INT8 quantisation needs the onnx package "
            "(pip install 'mohe[int8]', or pip install onnx)")
        return None
    log(f"[int8] {out_path.name}: {reason}; rendering calibration frames and quantising "
        f"{fp32_path.name}")
    if tensors is None:
        tensors = calibration_tensors(fp32_path, calibration_frames())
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
            "quantization": QUANTIZATION,
        },
        "source": {
            **{k: v for k, v in fp32_meta.get("source", {}).items()
               if k in ("package", "version", "integrity")},
            "file": fp32_path.name,
            "sha256": sha256_file(fp32_path),
        },
        "licences": fp32_meta.get("licences"),
        "calibration": {
            "frames": len(CALIBRATION_DISTANCES_M) * len(CALIBRATION_MOUNTS),
            "tensors": len(tensors),
            "tensors_sha256": tensors_sha256(tensors),
            "recipe": CALIBRATION_RECIPE,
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
    from app.models.provision import ensure_default_model

    fp32 = ensure_default_model(home / DEFAULT_MODEL_PATH, log=log)
    return ensure_int8_model(fp32, log) or fp32

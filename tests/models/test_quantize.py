"""INT8 NanoDet-m: made from the fp32 model on rendered frames, finds what fp32 finds."""

from __future__ import annotations

import importlib.util
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from scenes import render_person, scene_profile

from app.core.types import U8
from app.detection.boxes import box_iou
from app.detection.detector import Detector
from app.models import quantize
from app.models.provision import sidecar_path
from app.models.quantize import (
    CALIBRATION_RECIPE,
    calibration_frames,
    calibration_tensors,
    ensure_int8_model,
    int8_path,
    stale_reason,
    tensors_sha256,
)
from app.pipeline.estimate import estimate_frame
from app.pipeline.options import EstimateOptions

# Looked for, not imported: importing onnx costs 0.7 s, which every pytest-xdist worker
# would pay while collecting; the tests that use it import it themselves.
if importlib.util.find_spec("onnx") is None:
    pytest.skip("onnx is not installed (the int8 extra)", allow_module_level=True)


@pytest.fixture(scope="module")
def frames() -> list[U8]:
    """The recipe's calibration frames, rendered now."""
    rendered: list[U8] = calibration_frames()
    return rendered


@pytest.fixture(scope="module")
def rendered(nanodet_path: Path, frames: list[U8]) -> str:
    """The digest of the calibration tensors the embedded model's detector builds now."""
    digest: str = tensors_sha256(calibration_tensors(nanodet_path, frames))
    return digest


@pytest.fixture(scope="module")
def made(
    nanodet_path: Path, rendered: str, tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, Path]:
    """(fp32, int8): a copy of the embedded model and the INT8 model made from it under
    today's recipe. Quantising is deterministic (the same inputs give the same file), so
    the provisioned one (`make model`) is copied when it is current, down to the tensors
    rendered now; otherwise it is made here (about 13 CPU s)."""
    folder = tmp_path_factory.mktemp("models")
    fp32 = folder / nanodet_path.name
    shutil.copyfile(nanodet_path, fp32)
    shutil.copyfile(sidecar_path(nanodet_path), sidecar_path(fp32))
    provisioned = int8_path(nanodet_path)
    if stale_reason(nanodet_path, provisioned, rendered) is None:
        shutil.copyfile(provisioned, int8_path(fp32))
        shutil.copyfile(sidecar_path(provisioned), sidecar_path(int8_path(fp32)))
    lines: list[str] = []
    out = ensure_int8_model(fp32, lines.append)
    assert out == int8_path(fp32) and out.is_file()
    assert lines[-1].startswith(("wrote ", "model "))
    assert stale_reason(fp32, out, rendered) is None
    return fp32, out


def test_a_missing_int8_model_is_made_beside_the_fp32_one_with_its_sidecar(
    nanodet_path: Path, frames: list[U8], rendered: str, tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The making path, calibrated on one frame's tensors (a model for this check only: the
    recipe's own is the one the other tests check)."""
    fp32 = tmp_path / nanodet_path.name
    shutil.copyfile(nanodet_path, fp32)
    shutil.copyfile(sidecar_path(nanodet_path), sidecar_path(fp32))
    monkeypatch.setattr(quantize, "calibration_frames", lambda: frames[:1])
    lines: list[str] = []
    out = ensure_int8_model(fp32, lines.append)
    assert out == int8_path(fp32) and out.is_file()
    assert lines[0].startswith(f"[int8] {out.name}: not made yet; rendering calibration")
    assert lines[-1] == f"wrote {out} and {sidecar_path(out).name}"
    meta = json.loads(sidecar_path(out).read_text())
    assert meta["source"]["file"] == fp32.name and meta["calibration"]["tensors"] == 10
    assert stale_reason(fp32, out) is None  # what it says it is: this fp32, today's recipe
    # … but not calibrated on the recipe's tensors, which the full check finds
    assert stale_reason(fp32, out, rendered) == (
        "its calibration tensors differ from the ones rendered now")
    assert Detector.from_path(out).class_names == Detector.from_path(fp32).class_names


def _best_person(detector: Detector, frame: np.ndarray) -> tuple[np.ndarray, float]:
    """The most confident person the default pipeline (guided tiles) finds."""
    det = estimate_frame(frame, scene_profile(), detector, EstimateOptions()).detections
    assert len(det), "no person found"
    best = int(np.argmax(det.confidence))
    return det.xyxy[best], float(det.confidence[best])


@pytest.mark.slow
@pytest.mark.parametrize("distance_m", [6.0, 25.0])
def test_int8_finds_the_person_fp32_finds(
    made: tuple[Path, Path], detector: Detector, distance_m: float
) -> None:
    int8 = Detector.from_path(made[1])
    assert int8.class_names == detector.class_names
    frame = render_person(scene_profile(), distance_m=distance_m, height_m=1.75)
    box32, conf32 = _best_person(detector, frame)
    box8, conf8 = _best_person(int8, frame)
    assert box_iou(box32[None], box8[None])[0, 0] > 0.85
    assert abs(conf8 - conf32) < 0.2


def test_int8_is_smaller_and_says_what_it_came_from(made: tuple[Path, Path]) -> None:
    fp32, int8 = made
    assert int8.stat().st_size < fp32.stat().st_size / 3  # 8-bit weights
    meta = json.loads(sidecar_path(int8).read_text())
    assert meta["source"]["file"] == fp32.name
    assert "QDQ" in meta["model"]["quantization"] and meta["calibration"]["tensors"] > 0


def test_a_changed_fp32_model_makes_the_int8_one_stale(
    made: tuple[Path, Path], tmp_path: Path
) -> None:
    fp32, int8 = made
    assert stale_reason(fp32, int8) is None
    lines: list[str] = []
    assert ensure_int8_model(fp32, lines.append) == int8
    assert lines == [f"model {int8} is up to date (made from {fp32.name})"]
    other = tmp_path / fp32.name
    other.write_bytes(fp32.read_bytes() + b"\0")
    assert stale_reason(other, int8) is not None


def test_without_onnx_the_int8_model_is_skipped_with_a_reason(
    tmp_path: Path, nanodet_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "onnx", None)  # import onnx raises ImportError
    lines: list[str] = []
    assert ensure_int8_model(tmp_path / nanodet_path.name, lines.append) is None
    assert "needs the onnx package" in lines[0]


def test_the_sidecar_pins_the_calibration_and_a_changed_one_is_stale(
    made: tuple[Path, Path], rendered: str, frames: list[U8], tmp_path: Path
) -> None:
    fp32, int8 = made
    calibration = json.loads(sidecar_path(int8).read_text())["calibration"]
    assert calibration["recipe"] == CALIBRATION_RECIPE and calibration["recipe"]["shrink"] == "area"
    assert calibration["tensors_sha256"] == rendered  # the same inputs render the same digest
    assert stale_reason(fp32, int8, rendered) is None
    # The service's own shrink gives other calibration tensors: the recipe is what pins them.
    fast = Detector.from_path(fp32)
    assert fast.shrink == "fast"
    frame = frames[0]
    pinned = Detector.from_path(fp32, shrink="area").prepare(frame, input_mode="fixed")
    served = fast.prepare(frame, input_mode="fixed")
    assert not np.array_equal(pinned.inputs[0].tensor, served.inputs[0].tensor)
    # A copy whose sidecar has another recipe, or other tensors, is stale and says why.
    folder = tmp_path / "copy"
    folder.mkdir()
    for path in (fp32, sidecar_path(fp32), int8):
        shutil.copyfile(path, folder / path.name)
    side = json.loads(sidecar_path(int8).read_text())
    side["calibration"]["recipe"] = {**CALIBRATION_RECIPE, "shrink": "fast"}
    sidecar_path(folder / int8.name).write_text(json.dumps(side))
    copy_fp32, copy_int8 = folder / fp32.name, folder / int8.name
    assert stale_reason(copy_fp32, copy_int8) == "made under another calibration recipe"
    side["calibration"]["recipe"] = CALIBRATION_RECIPE
    side["calibration"]["tensors_sha256"] = "0" * 64
    sidecar_path(copy_int8).write_text(json.dumps(side))
    assert stale_reason(copy_fp32, copy_int8) is None  # the cheap check renders nothing
    assert stale_reason(copy_fp32, copy_int8, rendered) == (
        "its calibration tensors differ from the ones rendered now")


def test_models_info_says_how_the_int8_model_was_made_and_whether_it_is_current(
    made: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from app.cli import main

    fp32, int8 = made
    assert main(["models", "info", str(int8)]) == 0
    out = capsys.readouterr().out
    assert "int8     onnxruntime quantize_static: QDQ" in out
    assert "modes tiles, fixed, shrink area" in out
    digest = json.loads(sidecar_path(int8).read_text())["calibration"]["tensors_sha256"]
    assert f"tensors sha256 {digest}" in out
    assert f"made of  {fp32.name}" in out and out.rstrip().endswith("current")
    # The same INT8 file beside another fp32 model: said to be stale, and why.
    folder = tmp_path / "other"
    folder.mkdir()
    shutil.copyfile(int8, folder / int8.name)
    shutil.copyfile(sidecar_path(int8), sidecar_path(folder / int8.name))
    (folder / fp32.name).write_bytes(fp32.read_bytes() + b"\0")
    assert main(["models", "info", str(folder / int8.name)]) == 0
    out = capsys.readouterr().out
    assert f"STALE: made from another {fp32.name} (run `mohe models fetch`)" in out


def _session_ops(model: Path, tmp_path: Path) -> list[str]:
    """The op kinds ONNX Runtime runs for ``model`` after its graph optimisations."""
    import onnx
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.optimized_model_filepath = str(tmp_path / "optimised.onnx")
    ort.InferenceSession(str(model), options, providers=["CPUExecutionProvider"])
    return [n.op_type for n in onnx.load(options.optimized_model_filepath).graph.node]


def test_the_int8_model_runs_convolutions_and_concatenations_in_uint8(
    made: tuple[Path, Path], tmp_path: Path
) -> None:
    ops = _session_ops(made[1], tmp_path)
    assert ops.count("QLinearConv") == 34 and ops.count("QLinearConcat") == 12
    assert ops.count("QLinearLeakyRelu") == 28
    # No fp32 op or dequantise / quantise round trip between the convolutions: only the
    # input's quantise, the FPN's adds and upsampling and the fp32 head are left.
    for kind in ("LeakyRelu", "Concat", "Pad"):
        assert kind not in ops
    assert ops.count("QuantizeLinear") <= 6


def test_each_concat_rounds_its_own_inputs_once_on_its_output_scale(
    made: tuple[Path, Path]
) -> None:
    import onnx

    graph = onnx.load(str(made[1])).graph
    producer = {out: node for node in graph.node for out in node.output}
    readers: dict[str, list[str]] = {}
    for node in graph.node:
        for name in node.input:
            readers.setdefault(name, []).append(node.name)
    shared = 0
    for concat in (n for n in graph.node if n.op_type == "Concat"):
        (after,) = (n for n in graph.node if concat.output[0] in n.input)
        assert after.op_type == "QuantizeLinear"
        for name in concat.input:
            dq = producer[name]
            assert dq.op_type == "DequantizeLinear"
            if readers[dq.output[0]] == [concat.name]:
                assert dq.input[1:] == after.input[1:]
                shared += 1
    assert shared == 12  # the LeakyReLU branch of every ShuffleNet unit
    # Nothing is left that no node reads (ONNX Runtime would warn of it at every load).
    read = {name for node in graph.node for name in node.input} | {o.name for o in graph.output}
    assert [init.name for init in graph.initializer if init.name not in read] == []


def test_folding_the_pool_padding_keeps_the_pool_s_output(tmp_path: Path) -> None:
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper

    from app.models.quantize import fold_pool_padding

    def pool_model(value: float) -> onnx.ModelProto:
        graph = helper.make_graph(
            [helper.make_node("Pad", ["x", "pads", "value"], ["padded"], mode="constant"),
             helper.make_node("MaxPool", ["padded"], ["y"], kernel_shape=[3, 3],
                              strides=[2, 2])],
            "pool", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 2, 9, 8])],
            [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)],
            [numpy_helper.from_array(np.array([0, 0, 1, 1, 0, 0, 1, 1], np.int64), "pads"),
             numpy_helper.from_array(np.array(value, np.float32), "value")])
        return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])

    x = np.random.default_rng(0).normal(size=(1, 2, 9, 8)).astype(np.float32) - 3.0
    for value, folds in ((-np.inf, 1), (0.0, 0)):
        path = tmp_path / f"pool{value}.onnx"
        onnx.save(pool_model(value), str(path))
        before = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(
            None, {"x": x})[0]
        assert fold_pool_padding(path) == folds
        kinds = [n.op_type for n in onnx.load(str(path)).graph.node]
        assert kinds == (["MaxPool"] if folds else ["Pad", "MaxPool"])
        after = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(
            None, {"x": x})[0]
        np.testing.assert_array_equal(after, before)  # a zero pad stays: the values are < 0

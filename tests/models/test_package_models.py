"""CenterNet and MoveNet from the package: the TF.js fix-up, names, and the converted models."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from support import REPO

from app.core.paths import package_model_path, resolve_model
from app.models.package_models import fix_tfjs_graph
from app.models.provision import ProvisionError

CENTERNET = package_model_path("centernet", REPO / "models")


def _graph(tmp_path: Path, nodes: list[dict[str, object]]) -> Path:
    path = tmp_path / "model.json"
    path.write_text(json.dumps({"modelTopology": {"node": nodes}}), encoding="utf-8")
    return path


def test_fix_up_adds_the_attributes_tensorflow_wants(tmp_path: Path) -> None:
    path = _graph(tmp_path, [
        {"name": "c", "op": "_FusedConv2D", "attr": {"num_args": {"i": "2"}}},
        {"name": "d", "op": "FusedDepthwiseConv2dNative", "attr": {"num_args": {"i": "1"}}},
        {"name": "k", "op": "TopKV2", "attr": {"sorted": {"b": True}}},
        {"name": "a", "op": "AddV2", "attr": {}},
    ])
    assert fix_tfjs_graph(path) == {"_FusedConv2D": 1, "FusedDepthwiseConv2dNative": 1,
                                    "TopKV2": 1}
    nodes = json.loads(path.read_text())["modelTopology"]["node"]
    assert nodes[0]["attr"]["TArgs"] == {"list": {"type": ["DT_FLOAT", "DT_FLOAT"]}}
    assert nodes[2]["attr"]["index_type"] == {"type": "DT_INT32"}
    assert nodes[2]["attr"]["Tk"] == {"type": "DT_INT32"}
    assert fix_tfjs_graph(path) == {}  # a fixed graph needs nothing more


def test_models_are_named_or_given_by_path(tmp_path: Path) -> None:
    assert resolve_model("centernet", tmp_path) == tmp_path / "centernet" / "centernet.onnx"
    assert resolve_model("own/yolo.onnx", tmp_path) == Path("own/yolo.onnx")
    assert resolve_model("yolo.onnx", tmp_path) == Path("yolo.onnx")


def test_unknown_package_models_are_refused() -> None:
    from app.models.package_models import ensure_package_model

    with pytest.raises(ProvisionError, match="unknown model 'yolo'; choose from centernet"):
        ensure_package_model("yolo")


@pytest.mark.skipif(not CENTERNET.is_file(), reason="CenterNet not provisioned (mohe models fetch)")
def test_converted_centernet_finds_the_astronaut(astronaut: np.ndarray) -> None:
    from app.detection.detector import Detector

    detector = Detector.from_path(CENTERNET, input_mode="fixed")
    assert detector.info.layout == "nms" and detector.info.input_size == 512
    found = detector.detect(astronaut).detections
    best = int(np.argmax(found.confidence))
    assert found.labels[best] == "person" and found.confidence[best] > 0.5
    x1, y1, x2, y2 = found.xyxy[best].tolist()
    assert x1 < 40 and y1 < 40 and 330 < x2 < 400 and y2 > 480  # the suit, head to crop edge
    with pytest.raises(ValueError, match=r"native.*fixed 512"):
        detector.detect(astronaut, input_mode="native")


def test_a_profile_names_its_model(tmp_path: Path) -> None:
    from app.camera.profile import CameraProfile
    from app.pipeline.detector_sessions import detector_spec

    profile = json.loads((REPO / "calibrations" / "kitti.json").read_text())
    named = CameraProfile.model_validate({**profile, "detector": {"model": "centernet"}})
    default = tmp_path / "models" / "nanodet-m" / "nanodet-m.onnx"
    expected = tmp_path / "models" / "centernet" / "centernet.onnx"
    assert detector_spec(named, default).model == expected

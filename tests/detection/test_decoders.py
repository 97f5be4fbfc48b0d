"""Each decoder against a tiny ONNX model emitting known tensors in its layout."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest
from onnx_graphs import constant_model

from app.detection.coco import COCO80
from app.detection.decoders import detect_layout
from app.detection.detector import Detector, parse_names

# A 1280x720 frame letterboxed into 640x640: scale 0.5, 140 px of padding above and below.
FRAME = np.zeros((720, 1280, 3), np.uint8)
SCALE, PAD_Y = 0.5, 140.0


def _to_input_cxcywh(xyxy: list[float]) -> list[float]:
    x1, y1, x2, y2 = (np.array(xyxy) * SCALE + [0, PAD_Y, 0, PAD_Y]).tolist()
    return [(x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1]


PERSON = [100.0, 200.0, 300.0, 600.0]  # frame px
CAR = [800.0, 300.0, 1000.0, 420.0]


def _v8_tensor(num_classes: int = 80, anchors: int = 100) -> npt.NDArray[np.float32]:
    out = np.zeros((1, 4 + num_classes, anchors), np.float32)
    rows = [
        (PERSON, 0, 0.9),
        ([p + 4 for p in PERSON], 0, 0.6),  # duplicate of the person: suppressed by NMS
        (CAR, 1 if num_classes == 2 else 2, 0.8),
        ([50.0, 50.0, 90.0, 90.0], 0, 0.2),  # below the 0.25 threshold
    ]
    for k, (box, cls, score) in enumerate(rows):
        out[0, :4, k] = _to_input_cxcywh(box)
        out[0, 4 + cls, k] = score
    return out


def test_yolov8_layout_decoded_and_unmapped(tmp_path: Path) -> None:
    model = constant_model(tmp_path / "v8.onnx", [_v8_tensor()])
    det = Detector.from_path(model, input_mode="fixed")
    assert det.info.layout == "yolov8"
    assert det.class_names == COCO80  # 80 classes and no names metadata
    out = det.detect(FRAME).detections
    assert out.labels == ["person", "car"]
    np.testing.assert_allclose(out.xyxy, [PERSON, CAR], atol=1e-3)
    np.testing.assert_allclose(out.confidence, [0.9, 0.8], atol=1e-6)


def test_yolov5_layout_multiplies_objectness(tmp_path: Path) -> None:
    out = np.zeros((1, 200, 85), np.float32)
    out[0, 0, :4] = _to_input_cxcywh(PERSON)
    out[0, 0, 4], out[0, 0, 5] = 0.9, 0.8  # objectness 0.9 x person 0.8 = 0.72
    out[0, 1, :4] = _to_input_cxcywh(CAR)
    out[0, 1, 4], out[0, 1, 5 + 2] = 0.5, 0.4  # 0.2 < 0.25: dropped
    det = Detector.from_path(constant_model(tmp_path / "v5.onnx", [out]), input_mode="fixed")
    assert det.info.layout == "yolov5"
    got = det.detect(FRAME).detections
    assert got.labels == ["person"]
    np.testing.assert_allclose(got.confidence, [0.72], atol=1e-6)
    np.testing.assert_allclose(got.xyxy, [PERSON], atol=1e-3)


def test_end_to_end_nms_layout(tmp_path: Path) -> None:
    out = np.zeros((1, 300, 6), np.float32)
    for k, (box, score, cls) in enumerate([(PERSON, 0.9, 0), (CAR, 0.7, 2)]):
        x1, y1, x2, y2 = (np.array(box) * SCALE + [0, PAD_Y, 0, PAD_Y]).tolist()
        out[0, k] = [x1, y1, x2, y2, score, cls]
    det = Detector.from_path(constant_model(tmp_path / "nms.onnx", [out]), input_mode="fixed")
    assert det.info.layout == "nms"
    got = det.detect(FRAME, conf=0.5).detections
    assert got.labels == ["person", "car"]
    np.testing.assert_allclose(got.xyxy, [PERSON, CAR], atol=1e-3)
    assert len(det.detect(FRAME, conf=0.8).detections) == 1


def _nanodet_outputs(size: int = 416) -> tuple[list[npt.NDArray[np.float32]], list[float]]:
    """Six NanoDet outputs (scores and distributions per stride, shuffled order) with one
    confident cell: stride 16, row 5, column 7, distances 3, 2, 4, 6 strides (l, t, r, b)."""
    outs = []
    for stride in (8, 16, 32):
        g = size // stride
        scores = np.zeros((1, g * g, 80), np.float32)
        logits = np.zeros((1, g * g, 44), np.float32)
        if stride == 16:
            i = 5 * g + 7
            scores[0, i, 2] = 0.8  # car
            for side, bin_ in enumerate((3, 2, 4, 6)):
                logits[0, i, side * 11 + bin_] = 30.0  # softmax -> one-hot at that bin
        outs += [logits, scores]
    cx, cy = (7 + 0.5) * 16, (5 + 0.5) * 16
    expected = [cx - 3 * 16, cy - 2 * 16, cx + 4 * 16, cy + 6 * 16]
    return outs[::-1], expected


def test_nanodet_multi_output_identified_by_shape(tmp_path: Path) -> None:
    outs, expected = _nanodet_outputs()
    model = constant_model(tmp_path / "nd.onnx", outs, input_hw=(416, 416))
    det = Detector.from_path(model, input_mode="fixed")
    assert det.info.layout == "nanodet"
    got = det.detect(np.zeros((416, 416, 3), np.uint8)).detections
    assert got.labels == ["car"]
    np.testing.assert_allclose(got.xyxy, [expected], atol=1e-3)
    np.testing.assert_allclose(got.confidence, [0.8], atol=1e-6)


def test_class_names_from_ultralytics_metadata(tmp_path: Path) -> None:
    meta = {"names": "{0: 'person', 1: 'forklift'}", "imgsz": "[640, 640]"}
    model = constant_model(tmp_path / "v8.onnx", [_v8_tensor(num_classes=2)], metadata=meta)
    det = Detector.from_path(model, input_mode="fixed")
    assert det.class_names == ("person", "forklift")
    assert det.detect(FRAME).detections.labels == ["person", "forklift"]


def test_labels_override_and_mismatch(tmp_path: Path) -> None:
    model = constant_model(tmp_path / "v8.onnx", [_v8_tensor(num_classes=2)])
    det = Detector.from_path(model, input_mode="fixed", labels=["a", "b"])
    assert det.class_names == ("a", "b")
    with pytest.raises(ValueError, match="predicts 2 classes but 3 class names"):
        Detector.from_path(model, labels=["a", "b", "c"])


def test_labels_file_beside_the_model(tmp_path: Path) -> None:
    model = constant_model(tmp_path / "v8.onnx", [_v8_tensor(num_classes=2)])
    (tmp_path / "v8.names").write_text("pallet\n\nforklift\n", encoding="utf-8")
    assert Detector.from_path(model).class_names == ("pallet", "forklift")


def test_native_mode_needs_a_dynamic_model(tmp_path: Path) -> None:
    model = constant_model(tmp_path / "v8.onnx", [_v8_tensor()])
    with pytest.raises(ValueError, match="'native' needs a model with dynamic height/width"):
        Detector.from_path(model, input_mode="native")
    det = Detector.from_path(model, input_mode="fixed")
    with pytest.raises(ValueError, match="fixed 640 px input"):
        det.detect(FRAME, input_mode="native")
    with pytest.raises(ValueError, match=r"input_size=416, but v8\.onnx has a fixed 640x640"):
        Detector.from_path(model, input_size=416)


def test_bad_layout_and_missing_file(tmp_path: Path) -> None:
    model = constant_model(tmp_path / "v8.onnx", [_v8_tensor()])
    with pytest.raises(ValueError, match="layout must be 'auto' or one of"):
        Detector.from_path(model, layout="yolov99")
    with pytest.raises(FileNotFoundError, match="mohe models fetch"):
        Detector.from_path(tmp_path / "missing.onnx")


@pytest.mark.parametrize(
    ("shapes", "layout"),
    [
        ([[1, 84, 8400]], "yolov8"),
        ([[1, 25200, 85]], "yolov5"),
        ([[1, 300, 6]], "nms"),
        ([["batch", 300, 6]], "nms"),
        ([[1, 84, "anchors"]], "yolov8"),
        ([[1, "anchors", 85]], "yolov5"),
        ([[1, 2704, 80], [1, 2704, 44], [1, 676, 80], [1, 676, 44]], "nanodet"),
    ],
)
def test_detect_layout(shapes: list[list[int | str]], layout: str) -> None:
    assert detect_layout(shapes) == layout


def test_detect_layout_refuses_unknown_shapes() -> None:
    with pytest.raises(ValueError, match=r"cannot tell the model layout .*\[1, 1000\]"):
        detect_layout([[1, 1000]])


def test_parse_names() -> None:
    assert parse_names("{0: 'person', 1: 'bicycle'}") == ("person", "bicycle")
    assert parse_names("['a', 'b']") == ("a", "b")
    with pytest.raises(ValueError, match=r"keys must be 0\.\.N-1"):
        parse_names("{1: 'a'}")


def test_each_box_keeps_its_best_classes_through_nms(tmp_path: Path) -> None:
    """The detector's runner-up classes survive NMS with their box: a small box called
    "person" at 0.5 whose second guess is "bottle" at 0.3 says so in its Detections."""
    out = _v8_tensor()
    out[0, 4 + 39, 0] = 0.3   # bottle, the person's runner-up
    out[0, 4 + 56, 0] = 0.1   # chair, third
    out[0, 4 + 7, 2] = 0.5    # the car's runner-up: truck
    det = Detector.from_path(constant_model(tmp_path / "v8.onnx", [out]), input_mode="fixed")
    got = det.detect(FRAME).detections
    assert got.labels == ["person", "car"]
    assert got.top_class_id is not None and got.top_score is not None
    assert got.top_class_id.shape == (2, 3) and got.top_score.shape == (2, 3)
    np.testing.assert_array_equal(got.top_class_id[:, 0], got.class_id)
    assert [COCO80[c] for c in got.top_class_id[0]] == ["person", "bottle", "chair"]
    np.testing.assert_allclose(got.top_score[0], [0.9, 0.3, 0.1], atol=1e-6)
    assert COCO80[got.top_class_id[1, 1]] == "truck"
    kept = got[np.array([1])]
    assert kept.top_class_id is not None and COCO80[kept.top_class_id[0, 1]] == "truck"


def test_nanodet_boxes_keep_their_best_classes(tmp_path: Path) -> None:
    outs, _ = _nanodet_outputs()
    model = constant_model(tmp_path / "nd.onnx", outs, input_hw=(416, 416))
    got = Detector.from_path(model, input_mode="fixed").detect(
        np.zeros((416, 416, 3), np.uint8)).detections
    assert got.top_class_id is not None and got.top_class_id.shape == (1, 3)
    assert got.top_class_id[0, 0] == 2

"""Detections: the value type every detector returns, validated on construction."""

from __future__ import annotations

import numpy as np
import pytest

from app.detection.coco import COCO80
from app.detection.types import Detections


@pytest.mark.parametrize("n", [0, 1, 5])
def test_shapes_and_selection(n: int) -> None:
    det = Detections(
        np.ones((n, 4), np.float32), np.full(n, 0.5, np.float32), np.zeros(n, np.int64), COCO80
    )
    assert len(det) == n
    assert det.xyxy.shape == (n, 4) and det.xyxy.dtype == np.float32
    assert det.labels == ["person"] * n
    assert len(det[det.confidence > 0.6]) == 0


def test_empty() -> None:
    det = Detections.empty(COCO80)
    assert det.xyxy.shape == (0, 4) and len(det) == 0 and det.class_names == COCO80


@pytest.mark.parametrize(
    ("xyxy", "conf", "cls", "message"),
    [
        (np.ones((2, 3)), np.ones(2), np.zeros(2), r"xyxy must have shape \(N, 4\), got \(2, 3\)"),
        (np.ones((2, 4)), np.ones(3), np.zeros(2), r"confidence must have shape \(2,\)"),
        (np.ones((2, 4)), np.ones(2), np.zeros(1), r"class_id must have shape \(2,\)"),
        (np.ones((1, 4)), np.ones(1), np.array([80]), r"class_id must lie in \[0, 80\)"),
    ],
)
def test_validation_names_expected_and_actual(
    xyxy: np.ndarray, conf: np.ndarray, cls: np.ndarray, message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        Detections(xyxy, conf, cls, COCO80)


def test_top_classes_are_validated_with_their_shapes() -> None:
    import re

    box = np.zeros((2, 4), np.float32)
    conf, ids = np.ones(2, np.float32), np.zeros(2, np.int64)
    names = ("person", "bottle", "chair")
    ok = Detections(box, conf, ids, names, np.array([[0, 1], [0, 2]]), np.ones((2, 2)))
    assert ok.top_class_id is not None and ok.top_class_id.dtype == np.int64
    assert ok.top_score is not None and ok.top_score.dtype == np.float32
    assert Detections(box, conf, ids, names).top_class_id is None
    with pytest.raises(ValueError, match="come together"):
        Detections(box, conf, ids, names, np.zeros((2, 2), np.int64))
    with pytest.raises(ValueError, match=re.escape("top_class_id must have shape (2, K >= 1)")):
        Detections(box, conf, ids, names, np.zeros((3, 2), np.int64), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="top_score must have the shape"):
        Detections(box, conf, ids, names, np.zeros((2, 2), np.int64), np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"top_class_id must lie in \[0, 3\)"):
        Detections(box, conf, ids, names, np.full((2, 2), 5), np.zeros((2, 2)))

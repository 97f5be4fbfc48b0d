"""People in stride on real frames (OpenCV's vtest.avi and messi5.jpg, from Debian's
opencv-doc): every hand-labelled person is found, and both the box and the keypoints put
head and foot where the labels say, to a few per cent of the person's pixel height."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from support import REPO, one_at_a_time

from app.core.paths import POSE_MODEL
from app.detection.detector import Detector
from app.detection.pose import PoseEstimator
from app.evaluation import opencv_samples
from app.evaluation.people_pixels import (
    LABELS,
    PersonLabel,
    evaluate_people,
    match_person,
    summary,
)


@pytest.fixture(scope="module")
def samples() -> Path:
    with one_at_a_time("opencv-doc"):  # one download however many workers ask
        try:
            return opencv_samples.fetch(REPO)
        except (RuntimeError, OSError, subprocess.SubprocessError) as exc:
            pytest.skip(f"OpenCV sample data (Debian opencv-doc) not available here: {exc}")


@pytest.fixture(scope="module")
def pose() -> PoseEstimator:
    path = REPO / "models" / POSE_MODEL / f"{POSE_MODEL}.onnx"
    if not path.is_file():
        pytest.skip(f"no {path}: `mohe models fetch` provisions MoveNet")
    return PoseEstimator.from_path(path)


def test_matching_takes_the_box_on_the_column_with_the_most_overlap() -> None:
    label = PersonLabel(100, 50.0, 150.0, "walking")
    boxes = np.array([[80, 40, 120, 160], [90, 110, 110, 150], [200, 50, 240, 150]], float)
    assert match_person(boxes, label) == 0
    assert match_person(boxes[1:], label) is None  # 40 % of the span: not this person
    assert match_person(np.zeros((0, 4)), label) is None


def test_people_in_stride_are_measured_within_a_few_per_cent(
    samples: Path, detector: Detector, pose: PoseEstimator
) -> None:
    results = evaluate_people(samples, detector, pose)
    assert len(results) == sum(len(v) for v in LABELS.values()) == 14
    assert all(r.box_height_px is not None for r in results), "a labelled person was missed"
    scores = summary(results)
    box, kp = scores["box"], scores["keypoints"]
    assert box["found"] == kp["found"] == 14
    # Measured (INT8 and fp32 NanoDet-m, MoveNet Lightning): box MAE 2.6 %, worst 5.4 %;
    # keypoints 5.1 %, worst 10.6 %, reading short (bias -5 %).
    assert box["mae_pct"] < 4.0 and box["max_abs_pct"] < 8.0, box
    assert kp["mae_pct"] < 8.0 and kp["max_abs_pct"] < 15.0, kp
    # Why people=box stays the default: on people in stride the box is the closer one.
    assert box["mae_pct"] < kp["mae_pct"]
    # MoveNet found ankles and a face on most of them (the back views have ears).
    assert sum(r.keypoints_used for r in results) >= 10


def test_mohe_eval_people_prints_both_methods(samples: Path, pose: PoseEstimator) -> None:
    run = subprocess.run([sys.executable, "-m", "app", "eval", "people", "--samples",
                          str(samples)], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert run.returncode == 0, run.stderr
    assert "box      : 14/14 found" in run.stdout
    assert "keypoints: 14/14 found" in run.stdout
    assert "vtest.avi#700" in run.stdout and "messi5.jpg" in run.stdout

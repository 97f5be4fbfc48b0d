"""A camera's frames share one detector plan: laid out once, not for every frame."""

from __future__ import annotations

import numpy as np
import pytest

from app.detection.detector import Detector

BAND = np.array([[0, 189, 1280, 539]], np.int64)


def test_the_frames_of_one_camera_share_one_plan(detector: Detector) -> None:
    first = detector.plan(1280, 720, "guided", BAND)
    assert detector.plan(1280, 720, "guided", BAND.copy()) is first
    assert detector.plan(1280, 720, "tiles") is detector.plan(1280, 720, "tiles")
    # Another band, size or mode is another plan.
    other = detector.plan(1280, 720, "guided", BAND + np.array([0, 100, 0, 0]))
    assert other is not first and other.shapes != first.shapes
    assert detector.plan(640, 360, "guided", BAND // 2) is not first
    assert detector.plan(1280, 720, "tiles").mode == "tiles"


def test_a_shared_plan_cannot_be_changed_by_one_frame(detector: Detector) -> None:
    planned = detector.plan(1280, 720, "guided", BAND)
    assert planned.layout is not None and planned.layout.rects is not None
    with pytest.raises(ValueError, match="read-only"):
        planned.layout.rects[0, 1] = 0
    tiles = detector.plan(1280, 720, "tiles").layout
    assert tiles is not None and tiles.grid is not None
    with pytest.raises(ValueError, match="read-only"):
        tiles.grid.xyxy_px[0, 0] = 5


def test_a_refused_plan_is_refused_every_time(detector: Detector) -> None:
    for _ in range(2):
        with pytest.raises(ValueError, match="inside the 1280x720 frame"):
            detector.plan(1280, 720, "guided", [[0, 189, 1400, 539]])

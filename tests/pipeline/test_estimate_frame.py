"""The pipeline with the real detector on rendered scenes of known height, level and pitched."""

from __future__ import annotations

import numpy as np
import pytest
from scenes import render_person, scene_profile

from app.detection.detector import Detector
from app.pipeline.estimate import EstimateOptions, estimate_frame


@pytest.mark.parametrize("pitch_deg", [0.0, 8.0])
def test_known_height_level_and_pitched(detector: Detector, pitch_deg: float) -> None:
    profile = scene_profile(pitch_deg)
    frame = render_person(profile, distance_m=6.0, height_m=1.8, lateral_m=-1.0)
    vertical = estimate_frame(frame, profile, detector, EstimateOptions(method="vertical"))
    mohe = estimate_frame(frame, profile, detector, EstimateOptions(method="mohe"))
    best = int(np.argmax(vertical.detections.confidence))
    assert vertical.detections.labels[best] == "person"
    assert vertical.heights.height_m[best] == pytest.approx(1.8, rel=0.05)
    assert vertical.heights.distance_m[best] == pytest.approx(6.0, rel=0.05)
    gap = abs(mohe.heights.height_m[best] - vertical.heights.height_m[best])
    if pitch_deg == 0.0:
        # Level camera: the paper's same-depth formula is exact, the two methods agree.
        assert gap < 1e-9
    else:
        # Pitched: the same-depth assumption parts from the exact height by centimetres.
        assert 0.005 < gap < 0.15


def test_empty_frame_gives_no_objects(detector: Detector) -> None:
    profile = scene_profile()
    blank = np.full((720, 1280, 3), 127, np.uint8)
    result = estimate_frame(blank, profile, detector, EstimateOptions())
    assert len(result.detections) == 0 and result.heights.height_m.shape == (0,)
    assert result.timings_ms["total"] >= result.timings_ms["inference"] > 0

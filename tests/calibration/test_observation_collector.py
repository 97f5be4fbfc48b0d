"""The observation collector `calibrate auto` and calibration sessions share, on given boxes."""

from __future__ import annotations

import numpy as np
import pytest

from app.calibration.auto import AutoOptions, ObservationCollector, too_few_observations
from app.detection.types import Detections

SIZE = (1280, 720)


def _person(x: float, foot_v: float, height_px: float, aspect: float) -> Detections:
    width = height_px / aspect
    box = [x - width / 2, foot_v - height_px, x + width / 2, foot_v]
    return Detections(np.array([box], dtype=np.float32), np.array([0.8], dtype=np.float32),
                      np.array([0]), ("person",))


def _walk(options: AutoOptions, wide_every: int = 0) -> ObservationCollector:
    """A walker coming nearer (1.36 times taller than wide), every ``wide_every``-th box
    bent over (0.9)."""
    collector = ObservationCollector(options)
    for i in range(30):
        aspect = 0.9 if wide_every and i % wide_every == wide_every - 1 else 1.36
        collector.add(_person(400 + 15 * i, 420 + 9 * i, 150 + 5 * i, aspect), SIZE)
    return collector


def test_the_upright_bar_follows_the_walkers_own_shape() -> None:
    found = _walk(AutoOptions(), wide_every=5).collected()
    assert len(found.track) == 24 and found.dropped["upright"] == 6
    assert len(set(found.track)) == 1
    assert found.aspect_median == pytest.approx(1.36, abs=0.01)


def test_a_fixed_bar_drops_the_walker_and_the_refusal_says_which_option_to_change() -> None:
    options = AutoOptions(min_person_aspect=1.8)
    found = _walk(options).collected()
    assert len(found.track) == 0 and found.dropped["upright"] == 30
    cli = too_few_observations(found, options, "cli")
    assert "30 not upright (height/width at least 1.8)" in cli
    assert "lower --min-aspect" in cli and "median height/width is 1.36" in cli
    assert "lower min_aspect" in too_few_observations(found, options, "api")


def test_boxes_of_a_smaller_frame_land_in_the_cameras_pixels() -> None:
    collector = ObservationCollector(AutoOptions(), SIZE)
    collector.add(_person(320, 300, 100, 2.5), (640, 360))
    found = collector.collected()
    assert found.image_size == SIZE
    assert found.foot_px[0] == pytest.approx([640.5, 600.5], abs=1e-3)
    assert found.head_px[0, 1] == pytest.approx(400.5, abs=1e-3)


def test_no_frames_and_no_boxes_say_so() -> None:
    empty = ObservationCollector(AutoOptions(), SIZE).collected()
    assert empty.frames == 0 and len(empty.track) == 0
    assert "no frames yet" in too_few_observations(empty, AutoOptions(), "api")

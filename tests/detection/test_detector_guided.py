"""Detector ``guided`` mode: the caller's regions at native resolution plus the whole frame."""

from __future__ import annotations

import numpy as np
import pytest
from scenes import render_person, scene_profile

from app.detection.detector import Detector
from app.detection.tiling import TileGrid, inside_any_tile, merge_tile_boxes


@pytest.fixture(scope="module")
def street() -> np.ndarray:
    return render_person(scene_profile(), distance_m=25.0, height_m=1.75)


def test_inputs_are_only_as_large_as_the_band(detector: Detector, street: np.ndarray) -> None:
    job = detector.prepare(street, input_mode="guided", regions=[[0, 189, 1280, 440]])
    shapes = [tuple(i.tensor.shape) for i in job.inputs]
    # The band is one input: 251 rows padded to the stride 32 -> 256, the full 1280 px
    # across (no overlapping 416 tiles); the whole frame 416 x 234 padded to 416 x 256 (not
    # a 416 x 416 letterbox).
    assert shapes == [(1, 3, 256, 1280), (1, 3, 256, 416)]
    detector.infer(job)


def test_without_regions_only_the_whole_frame_runs(detector: Detector, street: np.ndarray) -> None:
    out = detector.detect(street, input_mode="guided")
    assert out.tiles_px is None
    job = detector.prepare(street, input_mode="guided", regions=np.zeros((0, 4)))
    assert [tuple(i.tensor.shape) for i in job.inputs] == [(1, 3, 256, 416)]
    detector.infer(job)


def test_the_band_finds_the_far_person_the_whole_frame_misses(
    detector: Detector, street: np.ndarray
) -> None:
    whole = detector.detect(street, input_mode="guided").detections
    banded = detector.detect(street, input_mode="guided", regions=[[0, 189, 1280, 440]])
    assert "person" not in whole.labels
    assert "person" in banded.detections.labels


@pytest.mark.parametrize("region", [[0, 0, 1281, 720], [10, 10, 10, 50], [-1, 0, 100, 100]])
def test_a_region_outside_the_frame_is_refused(
    detector: Detector, street: np.ndarray, region: list[int]
) -> None:
    with pytest.raises(ValueError, match="inside the 1280x720 frame"):
        detector.detect(street, input_mode="guided", regions=[region])


def test_whole_frame_box_inside_a_tile_is_found_and_native_boxes_win_the_merge() -> None:
    grid = TileGrid(np.array([[0, 100, 416, 516]]), np.array([[False, True, True, True]]), 416)
    boxes = np.array([[50, 200, 90, 300], [50, 480, 90, 600], [48, 198, 92, 302]], np.float32)
    # Inside (8 px from the interior edges), across the bottom edge, inside again.
    assert inside_any_tile(boxes, grid, 8.0).tolist() == [True, False, True]
    # Two looks at one object, neither cut: the preferred (native) one wins its lower score.
    kept, score, _ = merge_tile_boxes(
        boxes[[0, 2]], np.array([0.5, 0.9], np.float32), np.zeros(2, np.int64),
        np.zeros(2, bool), prefer=np.array([True, False]),
    )
    assert kept.tolist() == [boxes[0].tolist()] and score.tolist() == [0.5]

"""Detector ``guided`` mode: the caller's regions at native resolution plus the whole frame."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from onnx_graphs import constant_model
from scenes import render_person, scene_profile

from app.detection.detector import Detector
from app.detection.tiling import TileGrid, inside_any_tile, merge_tile_boxes_indexed
from app.pipeline.plan import camera_regions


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
    kept, score, _, _ = merge_tile_boxes_indexed(
        boxes[[0, 2]], np.array([0.5, 0.9], np.float32), np.zeros(2, np.int64),
        np.zeros(2, bool), prefer=np.array([True, False]),
    )
    assert kept.tolist() == [boxes[0].tolist()] and score.tolist() == [0.5]


def test_a_fixed_size_models_guided_plan_counts_the_band_tiles(tmp_path: Path) -> None:
    # A 640x640 YOLO export runs the band as model-size tiles plus the whole frame, one batch.
    model = constant_model(tmp_path / "v8.onnx", [np.zeros((1, 84, 8400), np.float32)],
                           batch="N")
    det = Detector.from_path(model)
    assert not det.info.dynamic_hw
    frame = np.zeros((2160, 3840, 3), np.uint8)
    regions = camera_regions(scene_profile(), det, 3840, 2160)
    job = det.prepare(frame, input_mode="guided", regions=regions)
    batch = job.inputs[0].tensor.shape[0]
    job.release(det._pool)
    plan = det.plan(3840, 2160, "guided", regions)
    assert (plan.batch, plan.height_px, plan.width_px) == (batch, 640, 640) and batch > 2
    # Native 640 tiles over the band would be 13; larger tiles keep it to the tiles' count.
    assert batch <= det.tile_batch(3840, 2160)


def test_a_4k_band_runs_below_native_within_the_tiles_cost(
    detector: Detector, street: np.ndarray
) -> None:
    # The same street at 3840x2160: natively its band would be 3840 x 1056 px, 2.7x what
    # tiles mode feeds the session for this frame; it runs scaled to stay within that, and
    # the far person the whole-frame pass misses is still found where the 1280 frame has it.
    big = cv2.resize(street, (3840, 2160), interpolation=cv2.INTER_LINEAR)
    regions = camera_regions(scene_profile(), detector, 3840, 2160)
    job = detector.prepare(big, input_mode="guided", regions=regions)
    ran = tuple(item.tensor.shape[2:] for item in job.inputs)
    detector.infer(job)
    plan = detector.plan(3840, 2160, "guided", regions)
    assert plan.shapes == ran
    assert ran[0][1] < 3840 and ran[0][0] < regions[0, 3] - regions[0, 1]  # below native
    assert plan.pixels <= detector.plan(3840, 2160, "tiles").pixels
    assert "person" not in detector.detect(big, input_mode="guided").detections.labels
    small = detector.detect(street, input_mode="guided",
                            regions=camera_regions(scene_profile(), detector, 1280, 720))
    found = detector.detect(big, input_mode="guided", regions=regions).detections
    assert "person" in found.labels and "person" in small.detections.labels
    a = found.xyxy[found.labels.index("person")] / 3.0
    b = small.detections.xyxy[small.detections.labels.index("person")]
    inter = np.prod(np.clip(np.minimum(a[2:], b[2:]) - np.maximum(a[:2], b[:2]), 0, None))
    union = np.prod(a[2:] - a[:2]) + np.prod(b[2:] - b[:2]) - inter
    assert inter / union > 0.8

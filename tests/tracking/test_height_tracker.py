"""HeightTracker on synthetic boxes moving across frames."""

from __future__ import annotations

import numpy as np
import pytest

from app.tracking.tracker import HeightTracker


def _box(x: float, y: float = 100.0, w: float = 40.0, h: float = 80.0) -> list[float]:
    return [x, y, x + w, y + h]


def test_ids_stay_stable_for_two_moving_objects() -> None:
    tracker = HeightTracker()
    seen: list[list[int]] = []
    for t in range(10):
        ids, _ = tracker.step(
            [_box(100 + 8 * t), _box(400 - 5 * t, y=120)], ["person", "car"],
            [1.8, 1.5], [True, True],
        )
        seen.append(ids.tolist())
    assert all(frame == seen[0] for frame in seen)
    assert seen[0][0] != seen[0][1]


def test_crossing_objects_keep_their_ids() -> None:
    # Two people walking towards each other at nearly the same depth; at t = 5 their
    # boxes overlap with IoU 0.68, twice what either has with its own box a frame before.
    tracker = HeightTracker()
    ids_a, ids_b = [], []
    for t in range(11):
        a_box, b_box = _box(100 + 20 * t), _box(305 - 20 * t, y=104, h=84)
        # Order of detections flips half way, as a detector's would.
        boxes = [a_box, b_box] if t < 5 else [b_box, a_box]
        ids, _ = tracker.step(boxes, ["person", "person"], [1.7, 1.9], [True, True])
        a, b = (ids[0], ids[1]) if t < 5 else (ids[1], ids[0])
        ids_a.append(int(a))
        ids_b.append(int(b))
    assert len(set(ids_a)) == 1 and len(set(ids_b)) == 1
    assert ids_a[0] != ids_b[0]


def test_a_gap_of_missed_frames_keeps_the_id() -> None:
    tracker = HeightTracker(max_missed=3)
    first, _ = tracker.step([_box(100)], ["car"], [1.5], [True])
    tracker.step([_box(110)], ["car"], [1.5], [True])
    for _ in range(3):  # occluded for three frames: the track coasts on its velocity
        ids, heights = tracker.step(np.zeros((0, 4)), [], [], [])
        assert ids.shape == heights.shape == (0,)
    again, height = tracker.step([_box(150)], ["car"], [1.5], [True])
    assert again.tolist() == first.tolist()
    assert height[0] == pytest.approx(1.5)


def test_a_gap_longer_than_max_missed_starts_a_new_track() -> None:
    tracker = HeightTracker(max_missed=1)
    first, _ = tracker.step([_box(100)], ["car"], [1.5], [True])
    for _ in range(2):
        tracker.step(np.zeros((0, 4)), [], [], [])
    assert len(tracker) == 0
    again, _ = tracker.step([_box(100)], ["car"], [1.5], [True])
    assert again[0] != first[0]


def test_track_median_rejects_an_outlier_frame() -> None:
    tracker = HeightTracker(estimator="median")
    per_frame = [1.50, 1.52, 1.48, 2.60, 1.51, 1.49]  # frame 3: a merged box
    track_heights = []
    for t, h in enumerate(per_frame):
        _, th = tracker.step([_box(100 + 3 * t)], ["car"], [h], [True])
        track_heights.append(float(th[0]))
    assert track_heights[3] == pytest.approx(1.51)  # median of 1.50 1.52 1.48 2.60
    assert track_heights[-1] == pytest.approx(1.505)
    assert abs(track_heights[3] - 1.5) < abs(per_frame[3] - 1.5) / 50


def test_invalid_heights_do_not_enter_the_track() -> None:
    tracker = HeightTracker()
    _, th = tracker.step([_box(100)], ["car"], [9.9], [False])  # e.g. foot outside the ROI
    assert np.isnan(th[0])
    _, th = tracker.step([_box(102)], ["car"], [np.nan], [True])
    assert np.isnan(th[0])
    _, th = tracker.step([_box(104)], ["car"], [1.6], [True])
    assert th[0] == pytest.approx(1.6)


def test_history_keeps_only_recent_heights() -> None:
    tracker = HeightTracker(history=3, estimator="median")
    for t, h in enumerate([1.0, 1.0, 1.0, 2.0, 2.0]):
        _, th = tracker.step([_box(100 + t)], ["car"], [h], [True])
    assert th[0] == pytest.approx(2.0)


def test_memory_per_track_is_bounded_by_the_history() -> None:
    tracker = HeightTracker(history=50)
    for t in range(400):
        _, th = tracker.step([_box(100 + 0.1 * t)], ["car"], [1.0 if t < 200 else 1.6],
                             [True], height_sigma_m=[0.02], distance_m=[10.0])
    assert tracker._heights.shape == tracker._sigma.shape == (1, 50)
    # The first 200 frames (1.0 m) have left the history: only 1.6 m remains.
    assert th[0] == pytest.approx(1.6)


def _approaching_car(true_h: float = 1.5) -> tuple[list[float], list[float]]:
    """Heights of a car driving from 40 m to 6 m towards a camera 1.65 m up whose ground
    is pitched 0.75° off: relative error z·δθ/H, 32% at 40 m, 5% at 6 m; plus ±1 cm noise."""
    distance = np.linspace(40.0, 6.0, 30)
    noise = 0.01 * np.sin(np.arange(30) * 2.1)
    heights = true_h * (1.0 - distance * np.tan(np.radians(0.75)) / 1.65) + noise
    return heights.tolist(), distance.tolist()


def test_weighted_height_trusts_near_frames_over_far_biased_ones() -> None:
    heights, distance = _approaching_car()
    tracks = {}
    for estimator in ("weighted", "median"):
        tracker = HeightTracker(estimator=estimator)
        for t, (h, z) in enumerate(zip(heights, distance, strict=True)):
            _, th = tracker.step([_box(100 + 2 * t)], ["car"], [h], [True],
                                 height_sigma_m=[0.01], distance_m=[z])
        tracks[estimator] = float(th[0])
    # The median sits at the bias of the middle distance (23 m, 0.27 m); 1/σ² weights
    # (∝ 1/z²) centre the estimate at ≈ 13 m (0.16 m). A systematic ground error is
    # shrunk, not removed: only a better ground removes it.
    assert abs(tracks["median"] - 1.5) > 0.25
    assert abs(tracks["weighted"] - 1.5) < 0.65 * abs(tracks["median"] - 1.5)


def test_weighted_height_bounds_the_pull_of_outlier_frames() -> None:
    # A car at 10 m (σ ≈ 0.08 m from the ground term): 4 of 20 frames are merged boxes
    # measuring 2.6 m. A 1/σ² weighted mean would sit at 1.72 m; Huber stays near 1.5 m.
    per_frame = [2.6 if t % 5 == 2 else 1.5 + 0.01 * (-1) ** t for t in range(20)]
    tracker = HeightTracker()
    for t, h in enumerate(per_frame):
        _, th = tracker.step([_box(100 + t)], ["car"], [h], [True],
                             height_sigma_m=[0.02], distance_m=[10.0])
    assert abs(th[0] - 1.5) < 0.1
    assert abs(th[0] - 1.5) < 0.5 * abs(np.mean(per_frame) - 1.5)


def test_classes_do_not_share_tracks_but_vehicle_classes_do() -> None:
    tracker = HeightTracker()
    car, _ = tracker.step([_box(100)], ["car"], [1.5], [True])
    truck, _ = tracker.step([_box(101)], ["truck"], [1.6], [True])
    person, _ = tracker.step([_box(102)], ["person"], [1.7], [True])
    assert truck[0] == car[0]
    assert person[0] != car[0]


def test_small_fast_object_is_followed_by_centroid() -> None:
    tracker = HeightTracker(centroid_gate=0.5)
    first, _ = tracker.step([_box(100, w=10, h=20)], ["person"], [1.7], [True])
    # 11 px jump: the boxes no longer overlap (IoU 0) but the centre moved < 0.5 diagonal.
    nxt, _ = tracker.step([_box(111, w=10, h=20)], ["person"], [1.7], [True])
    assert nxt[0] == first[0]


def test_mismatched_inputs_are_rejected() -> None:
    with pytest.raises(ValueError, match="one class name"):
        HeightTracker().step([_box(0)], [], [1.0], [True])
    with pytest.raises(ValueError, match="distance"):
        HeightTracker().step([_box(0)], ["car"], [1.0], [True], distance_m=[1.0, 2.0])
    with pytest.raises(ValueError, match="iou_threshold"):
        HeightTracker(iou_threshold=0.0)
    with pytest.raises(ValueError, match="estimator"):
        HeightTracker(estimator="mean")
    with pytest.raises(ValueError, match="camera_height_m"):
        HeightTracker(camera_height_m=0.0)

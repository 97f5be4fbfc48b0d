"""HeightTracker.update on real pipeline results (measure() with a level-mount camera)."""

from __future__ import annotations

import numpy as np
import pytest

from app.camera.profile import CameraProfile, Ground, Intrinsics, Mount
from app.detection.types import Detections
from app.pipeline.estimate import measure
from app.pipeline.objects import MEASUREMENTS
from app.pipeline.options import EstimateOptions
from app.pipeline.track import FrameTracker

NAMES = ("person", "car")


def _profile(roi: list[tuple[float, float]] | None = None) -> CameraProfile:
    return CameraProfile(
        id="test",
        image_size=(640, 480),
        intrinsics=Intrinsics(fx=500.0, fy=500.0, cx=320.0, cy=240.0),
        ground=Ground(mount=Mount(height_m=1.5)),
        roi=roi,
    )


def _frame(profile: CameraProfile, x: float) -> Detections:
    # A 1.5 m tall object 10 m ahead: foot at v = 240 + 500·1.5/10 = 315, head at v = 240.
    return Detections(np.array([[x, 240.0, x + 30.0, 315.0]], np.float32),
                      np.array([0.9], np.float32), np.array([1]), NAMES)


def test_update_fills_track_fields_without_touching_the_rest() -> None:
    profile, tracker = _profile(), FrameTracker()
    ids = []
    for t in range(4):
        result = measure(_frame(profile, 300.0 + 4 * t), profile, EstimateOptions(),
                         width=640, height=480)
        tracked = tracker.update(result)
        assert tracked.track_id is not None and tracked.track_height_m is not None
        for name in MEASUREMENTS:  # the very arrays measured, untouched
            assert getattr(tracked.objects, name) is getattr(result.objects, name), name
        ids.append(int(tracked.track_id[0]))
        assert tracked.track_height_m[0] == pytest.approx(1.5, abs=1e-6)
    assert len(set(ids)) == 1


def test_update_ignores_heights_outside_the_roi() -> None:
    # An ROI over the left half only: the box's foot at u ≈ 515 lies outside it.
    profile = _profile(roi=[(0.0, 240.0), (320.0, 240.0), (320.0, 480.0), (0.0, 480.0)])
    result = measure(_frame(profile, 500.0), profile, EstimateOptions(), width=640, height=480)
    assert not result.heights.in_roi[0]
    tracked = FrameTracker().update(result)
    assert tracked.track_id is not None and tracked.track_id[0] >= 1
    assert tracked.track_height_m is not None and np.isnan(tracked.track_height_m[0])


def test_update_on_an_empty_frame() -> None:
    profile = _profile()
    result = measure(Detections.empty(NAMES), profile, EstimateOptions(), width=640, height=480)
    tracked = FrameTracker().update(result)
    assert tracked.track_id is not None and tracked.track_id.shape == (0,)


def test_update_weights_each_frame_by_its_distance() -> None:
    # One box seen through two ground models: a 1.5 m mount puts it 10 m away and 1.5 m
    # tall, a 3 m mount 20 m away and 3 m tall. The near reading's ground term is 4× smaller,
    # so it carries 16× the weight: the track sits near 1.5 m, not at the median 2.25 m.
    near, far = _profile(), _profile()
    far = far.model_copy(update={"ground": Ground(mount=Mount(height_m=3.0))})
    tracker = FrameTracker()
    for profile in (near, far):
        # A 3 m "car" is implausible; the weighting is what this test is about.
        result = measure(_frame(profile, 300.0), profile,
                         EstimateOptions(include_implausible=True), width=640, height=480)
        tracked = tracker.update(result)
    assert result.heights.height_m[0] == pytest.approx(3.0, rel=1e-3)
    assert tracked.track_height_m is not None
    assert 1.5 < tracked.track_height_m[0] < 1.65

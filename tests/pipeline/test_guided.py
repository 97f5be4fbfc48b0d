"""Geometry-guided tiles with the real detector on rendered scenes of known height."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from scenes import render_person, scene_profile

from app.camera.profile import CameraProfile
from app.detection.detector import Detector
from app.geometry.band import SAMPLE_STEP_PX
from app.geometry.henet import estimate_heights_from_points
from app.pipeline.estimate import estimate_frame, finish_frame, infer_frame, prepare_frame
from app.pipeline.guided import guided_regions, reliable_frame_px, tallest_object_m
from app.pipeline.options import EstimateOptions
from app.pipeline.plan import camera_regions, plan_image
from app.pipeline.plausibility import DUPLICATE

ROOT = Path(__file__).resolve().parents[2]


def _input_px(detector: Detector, frame: np.ndarray, profile: CameraProfile, mode: str) -> int:
    """Model-input pixels one frame costs in ``mode`` (the session time scales with them)."""
    options = EstimateOptions(input_mode=mode)
    job = prepare_frame(frame, plan_image(frame, profile, detector, options), detector)
    return sum(int(np.prod(i.tensor.shape)) // 3 for i in job.prepared.inputs)


def _person(result_labels: tuple[str, ...], confidence: np.ndarray) -> int:
    people = [i for i, label in enumerate(result_labels) if label == "person"]
    assert people, "no person found"
    return max(people, key=lambda i: float(confidence[i]))


def test_far_person_is_found_by_the_band_tiles_at_less_cost_than_tiles(
    detector: Detector,
) -> None:
    # 30 m ahead a 1.75 m person is about 58 px of the 1280 px frame, 19 px at the
    # whole-frame pass's scale: fixed mode misses it, the band's native tiles see it.
    profile = scene_profile()
    frame = render_person(profile, distance_m=30.0, height_m=1.75)
    fixed = estimate_frame(frame, profile, detector, EstimateOptions(input_mode="fixed"))
    # The detector alone does not call it a person there (at best a runner-up class).
    own = (fixed.detections.class_id if fixed.detector_class_id is None
           else fixed.detector_class_id)
    assert "person" not in [detector.class_names[i] for i in own.tolist()]
    guided = estimate_frame(frame, profile, detector, EstimateOptions(input_mode="guided"))
    best = _person(guided.detections.labels, guided.detections.confidence)
    assert guided.heights.height_m[best] == pytest.approx(1.75, rel=0.1)
    assert guided.heights.distance_m[best] == pytest.approx(30.0, rel=0.1)
    # What ran: tiles inside the band only, fewer input pixels than the 3x3 tiles mode.
    ((_, by0, _, by1),) = guided_regions(profile.geometry(), 1280, 720, 416, 1.0).tolist()
    assert guided.tiles_px is not None and len(guided.tiles_px) >= 1
    assert (guided.tiles_px[:, 1] >= by0).all() and (guided.tiles_px[:, 3] <= by1).all()
    assert by1 - by0 < 720
    ratio = _input_px(detector, frame, profile, "guided") / _input_px(
        detector, frame, profile, "tiles")
    assert ratio < 0.6


def test_near_person_below_the_band_is_measured_from_the_whole_frame_pass(
    detector: Detector,
) -> None:
    profile = scene_profile()
    frame = render_person(profile, distance_m=4.0, height_m=1.75)
    result = estimate_frame(frame, profile, detector, EstimateOptions())
    best = _person(result.detections.labels, result.detections.confidence)
    ((_, _, _, band_bottom),) = guided_regions(profile.geometry(), 1280, 720, 416, 1.0).tolist()
    assert result.heights.foot_px[best, 1] > band_bottom  # the foot is below every tile
    assert result.heights.height_m[best] == pytest.approx(1.75, rel=0.06)


def test_guided_is_the_default_mode(detector: Detector) -> None:
    profile = scene_profile()
    frame = render_person(profile, distance_m=10.0, height_m=1.75)
    default = estimate_frame(frame, profile, detector, EstimateOptions())
    guided = estimate_frame(frame, profile, detector, EstimateOptions(input_mode="guided"))
    tiles = estimate_frame(frame, profile, detector, EstimateOptions(input_mode="tiles"))
    assert default.tiles_px is not None and guided.tiles_px is not None
    assert np.array_equal(default.tiles_px, guided.tiles_px)
    assert tiles.tiles_px is not None and len(default.tiles_px) < len(tiles.tiles_px)


def test_a_shorter_smallest_object_needs_more_tiles() -> None:
    # A 0.3 m object is under the reliable size down to the bottom of the frame: two rows
    # of tiles; a 3 m one only near the horizon: one row.
    geometry = scene_profile().geometry()
    short = guided_regions(geometry, 1280, 720, 416, 0.3)[0]
    tall = guided_regions(geometry, 1280, 720, 416, 3.0)[0]
    assert short[3] - short[1] > 416 >= tall[3] - tall[1]
    assert short[3] == 720


def test_frames_prepared_before_either_runs_keep_their_own_inputs(detector: Detector) -> None:
    # The service prepares the next frame while the session runs the previous one: the two
    # must not share input buffers.
    profile = scene_profile()
    near = render_person(profile, distance_m=5.0, height_m=1.75, lateral_m=-1.5)
    far = render_person(profile, distance_m=12.0, height_m=1.75, lateral_m=2.0)
    options = EstimateOptions()
    job_near = prepare_frame(near, plan_image(near, profile, detector, options), detector)
    job_far = prepare_frame(far, plan_image(far, profile, detector, options), detector)
    got_far = finish_frame(job_far, detector, infer_frame(job_far, detector))
    got_near = finish_frame(job_near, detector, infer_frame(job_near, detector))
    for got, frame in ((got_near, near), (got_far, far)):
        alone = estimate_frame(frame, profile, detector, options)
        assert np.allclose(got.detections.xyxy, alone.detections.xyxy, atol=1e-3)


def test_near_person_reaching_out_of_the_band_is_measured_whole(detector: Detector) -> None:
    # Pitched 8 degrees down, a person 4 m away runs from inside the band to below it. The
    # band's own box of them stops 10 px short of its bottom edge (so the edge margin does
    # not call it cut); the whole-frame box, reaching past the edge, must win: before, the
    # fragment was reported, 1.87 m tall.
    profile = scene_profile(pitch_deg=8.0)
    frame = render_person(profile, distance_m=4.0, height_m=1.75, lateral_m=0.5)
    result = estimate_frame(frame, profile, detector, EstimateOptions(input_mode="guided"))
    people = [i for i, label in enumerate(result.detections.labels) if label == "person"]
    assert len(people) == 1
    ((_, _, _, band_bottom),) = guided_regions(profile.geometry(), 1280, 720, 416, 1.0).tolist()
    assert result.heights.foot_px[people[0], 1] > band_bottom
    assert result.heights.height_m[people[0]] == pytest.approx(1.75, rel=0.03)


def _demo_profile(roi: list[list[float]] | None = None) -> CameraProfile:
    """The shipped demo camera (examples/frame.jpg is one of its frames), with an ROI."""
    body = json.loads((ROOT / "calibrations" / "demo.json").read_text(encoding="utf-8"))
    return CameraProfile.model_validate({**body, "id": "demo", "roi": roi})


@pytest.mark.parametrize("roi", [
    [[0.0, 360.0], [1280.0, 360.0], [1280.0, 720.0], [0.0, 720.0]],  # the lower half
    [[0.0, 470.0], [1280.0, 470.0], [1280.0, 720.0], [0.0, 720.0]],  # just above the feet
])
def test_an_roi_holding_the_feet_leaves_the_height_unchanged(
    detector: Detector, roi: list[list[float]]
) -> None:
    # The ROI decides whose feet count, not where heads may be: the band keeps reaching
    # the head of the person standing inside it, so their box and height stay the same and
    # no torso fragment appears beside them.
    frame = cv2.imread(str(ROOT / "examples" / "frame.jpg"))
    assert frame is not None
    plain = estimate_frame(frame, _demo_profile(), detector, EstimateOptions())
    inside = estimate_frame(frame, _demo_profile(roi), detector, EstimateOptions())
    best = _person(plain.detections.labels, plain.detections.confidence)
    assert plain.heights.height_m[best] == pytest.approx(1.75, abs=0.02)
    measured = np.flatnonzero(np.isfinite(inside.heights.height_m))
    assert len(measured) == 1
    assert inside.heights.height_m[measured[0]] == pytest.approx(
        plain.heights.height_m[best], abs=0.001)
    assert DUPLICATE not in inside.heights.reason


def test_the_band_reaches_the_head_of_the_tallest_plausible_person(detector: Detector) -> None:
    # A camera 1.5 m up with an ROI starting below the horizon: a person of the tallest
    # plausible height standing on any small-object foot of the band inside the ROI has
    # their head inside it (the band's rows below those feet are its growth for accuracy).
    profile = _demo_profile([[0.0, 400.0], [1280.0, 400.0], [1280.0, 720.0], [0.0, 720.0]])
    tallest = tallest_object_m(profile)
    assert tallest == pytest.approx(2.3)
    ((_, y0, _, y1),) = camera_regions(profile, detector, 1280, 720).tolist()
    small_bottom = y1 - math.ceil(reliable_frame_px(1280, 720, detector.info.input_size))
    geometry = profile.geometry()
    for foot_v in range(400, small_bottom - SAMPLE_STEP_PX, 8):
        foot = np.array([[640.0, foot_v]])
        # The head row where this box measures the tallest height: scan up from the foot.
        for box_px in range(1, foot_v):
            got = estimate_heights_from_points(foot, foot - [0.0, box_px], geometry,
                                               sigma_px=0.0).height_m[0]
            if got >= tallest:
                break
        assert y0 <= foot_v - box_px, f"head of a {tallest} m person at row {foot_v} cut"

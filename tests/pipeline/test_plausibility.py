"""Plausible heights: junk objects keep their raw height but lose their height, track and count."""

from __future__ import annotations

import numpy as np
import pytest
from scenes import render_people, scene_profile

from app.detection.detector import Detector
from app.detection.types import Detections
from app.pipeline.estimate import estimate_frame, measure
from app.pipeline.options import EstimateOptions
from app.pipeline.plausibility import (
    BOX_TOO_SMALL,
    DUPLICATE,
    HELD,
    IMPLAUSIBLE_HEIGHT,
    REASONS,
    PlausibilityRules,
    implausible_reasons,
)
from app.pipeline.result_json import result_to_dict
from app.pipeline.track import FrameTracker

NAMES = ("person", "car", "truck", "traffic light", "forklift")


def _reasons(boxes: list[list[float]], ids: list[int], heights: list[float],
             confidence: list[float] | None = None,
             rules: PlausibilityRules | None = None) -> list[str | None]:
    out = implausible_reasons(np.array(boxes, float).reshape(-1, 4), np.array(ids, int), NAMES,
                              np.array(heights, float), rules or PlausibilityRules(),
                              confidence=None if confidence is None else np.array(confidence))
    return list(out)


def test_out_of_range_heights_are_flagged_per_class() -> None:
    box = [0.0, 0.0, 50.0, 100.0]
    reasons = _reasons([box] * 6, [0, 0, 1, 1, 4, 0], [0.25, 1.75, 0.9, 1.5, 9.0, float("nan")])
    # A 0.25 m "person" (a cone), a 0.9 m "car"; a custom class is never checked; a height
    # the geometry could not measure keeps its own reason (None here).
    assert reasons == [IMPLAUSIBLE_HEIGHT, None, IMPLAUSIBLE_HEIGHT, None, None, None]


def test_classes_that_never_stand_on_their_box_are_never_plausible() -> None:
    reasons = _reasons([[0, 0, 20, 40]] * 2, [3, 3], [1.0, float("nan")])
    assert reasons == [IMPLAUSIBLE_HEIGHT, IMPLAUSIBLE_HEIGHT]


def test_small_boxes_and_profile_overrides() -> None:
    rules = PlausibilityRules().with_overrides({"person": (0.2, 0.5)}, min_box_height_px=30)
    reasons = _reasons([[0, 0, 10, 20], [0, 0, 10, 40], [0, 0, 10, 40]], [0, 0, 0],
                       [0.3, 0.3, 1.75], rules=rules)
    assert reasons == [BOX_TOO_SMALL, None, IMPLAUSIBLE_HEIGHT]


def test_duplicates_within_a_class_group_lose_to_the_more_confident() -> None:
    walker, torso, other = [100, 100, 200, 400], [110, 150, 190, 300], [300, 100, 400, 400]
    van = [500, 100, 700, 250]
    reasons = _reasons([walker, torso, other, van, van], [0, 0, 0, 1, 2],
                       [1.75, 1.0, 1.7, 1.9, 1.9], confidence=[0.6, 0.4, 0.3, 0.5, 0.45])
    assert reasons == [None, DUPLICATE, None, None, DUPLICATE]


def test_two_equally_confident_boxes_of_one_object_are_measured_once() -> None:
    """A car found by two passes (or called "truck" and "car", one relabelled) at the same
    score is one object: the first box stands, the other is a duplicate."""
    car = [100.0, 300.0, 200.0, 380.0]
    again = [100.0, 301.0, 201.0, 380.0]
    reasons = _reasons([car, again, [300.0, 300.0, 400.0, 380.0]], [1, 1, 1], [1.5, 1.5, 1.5],
                       confidence=[0.38, 0.38, 0.38])
    assert reasons == [None, DUPLICATE, None]


@pytest.mark.parametrize("n", [0, 3])
def test_shapes_are_checked_and_empty_frames_pass(n: int) -> None:
    assert _reasons([[0, 0, 10, 40]] * n, [0] * n, [1.7] * n) == [None] * n
    with pytest.raises(ValueError, match="one class id and height per box: 2 boxes"):
        implausible_reasons(np.zeros((2, 4)), np.zeros(1, int), NAMES, np.zeros(2))


def test_bad_ranges_name_the_class() -> None:
    with pytest.raises(ValueError, match=r"'person'.*low < high"):
        PlausibilityRules(ranges_m={"person": (2.0, 1.0)})
    with pytest.raises(ValueError, match="min_box_height_px"):
        PlausibilityRules(min_box_height_px=float("nan"))


def _labelled(boxes: list[list[float]], names: list[str], conf: list[float]) -> Detections:
    return Detections(np.array(boxes, np.float32), np.array(conf, np.float32),
                      np.array([NAMES.index(n) for n in names], np.int64), NAMES)


def test_report_tracks_and_counts_leave_implausible_objects_out() -> None:
    profile = scene_profile(0.0)
    geo = profile.geometry()
    # Boxes of a 1.75 m person and a 0.3 m one 8 m ahead on the scene camera (level, 1.5 m up).
    f, cy, z = geo.K[1, 1], geo.K[1, 2], 8.0
    foot = cy + f * 1.5 / z
    boxes = [[600, foot - f * 1.75 / z, 660, foot], [800, foot - f * 0.3 / z, 820, foot]]
    det = _labelled(boxes, ["person", "person"], [0.5, 0.3])
    result = measure(det, profile, EstimateOptions(), width=1280, height=720)
    body = result_to_dict(FrameTracker().update(result), model="m")
    walker, cone = body["objects"]
    assert walker["height_m"] == pytest.approx(1.75, abs=0.01) and walker["track_id"] == 1
    assert cone["height_m"] is None and cone["reason"] == IMPLAUSIBLE_HEIGHT
    assert cone["height_raw_m"] == pytest.approx(0.3, abs=0.01)
    assert cone["track_id"] is None and cone["track_height_m"] is None
    assert body["counts"] == {"person": 1}

    everything = measure(det, profile, EstimateOptions(include_implausible=True),
                         width=1280, height=720)
    assert result_to_dict(everything, model="m")["counts"] == {"person": 2}
    assert everything.heights.reason == (None, None)


def test_a_profile_overrides_ranges_and_refuses_bad_ones() -> None:
    from pydantic import ValidationError

    from app.camera.profile import CameraProfile

    base = scene_profile(0.0).model_dump()
    toys = CameraProfile.model_validate(
        {**base, "plausibility": {"heights_m": {"person": [0.2, 0.5]}, "min_box_height_px": 5}}
    )
    f, cy, z = 1000.0, 360.0, 8.0
    foot = cy + f * 1.5 / z
    det = _labelled([[600, foot - f * 1.75 / z, 660, foot], [800, foot - f * 0.3 / z, 820, foot]],
                    ["person", "person"], [0.5, 0.3])
    result = measure(det, toys, EstimateOptions(), width=1280, height=720)
    assert result.heights.reason == (IMPLAUSIBLE_HEIGHT, None)
    with pytest.raises(ValidationError, match=r"heights_m\['car'\]"):
        CameraProfile.model_validate({**base, "plausibility": {"heights_m": {"car": [3, 1]}}})


def test_paper_like_scene_measures_only_the_walker(detector: Detector) -> None:
    """A walker crossing a ground with a dozen knee-high person-like figures (the cones the
    detector calls "person"): the walker in every frame, nothing else as a plausible person."""
    profile = scene_profile(4.0)
    cones = [(d, 0.3, x) for d in (5.0, 7.0, 9.0) for x in (-3.0, -1.5, 1.5, 3.0)]
    for lateral_m in (-2.0, 0.0, 2.0):
        frame = render_people(profile, [(8.0, 1.75, lateral_m), *cones])
        result = estimate_frame(frame, profile, detector, EstimateOptions())
        people = np.flatnonzero(np.isfinite(result.heights.height_m))
        assert len(people) == 1
        assert result.heights.height_m[people[0]] == pytest.approx(1.75, rel=0.05)
        raw = estimate_frame(frame, profile, detector, EstimateOptions(include_implausible=True))
        assert np.isfinite(raw.heights.height_m).sum() > 6  # what today's users saw


GROUND_NAMES = ("person", "bottle", "sports ball", "handbag", "traffic light", "chair",
                "suitcase", "cup", "backpack", "potted plant")


def _ground_reasons(boxes: list[list[float]], names: list[str], heights: list[float],
                    rules: PlausibilityRules | None = None) -> list[str | None]:
    ids = np.array([GROUND_NAMES.index(n) for n in names], int)
    return list(implausible_reasons(np.array(boxes, float).reshape(-1, 4), ids, GROUND_NAMES,
                                    np.array(heights, float), rules or PlausibilityRules()))


@pytest.mark.parametrize(("name", "height_m"), [
    ("bottle", 0.21), ("sports ball", 0.24), ("chair", 0.44), ("suitcase", 0.53),
    ("cup", 0.1), ("backpack", 0.45), ("handbag", 0.3), ("potted plant", 0.4),
])
def test_objects_standing_on_the_ground_are_measurable(name: str, height_m: float) -> None:
    """The paper's Table 1 objects (a 20 cm bottle, a 25 cm ball, a 40 cm chair, a 48 cm
    suitcase) and their kin, alone on the ground, keep their height."""
    assert _ground_reasons([[100, 300, 120, 330]], [name], [height_m]) == [None]
    assert _ground_reasons([[100, 300, 120, 330]], [name], [3.0]) == [IMPLAUSIBLE_HEIGHT]


def test_objects_a_person_holds_are_held_not_heights() -> None:
    walker = [100.0, 100.0, 160.0, 400.0]
    in_hand = [150.0, 230.0, 170.0, 270.0]       # a bottle at hip height, half outside
    on_back = [110.0, 140.0, 150.0, 220.0]       # a backpack wholly inside
    at_feet = [130.0, 370.0, 145.0, 399.0]       # a bottle on the ground at the feet
    far_away = [400.0, 300.0, 420.0, 330.0]      # a ball on the ground elsewhere
    reasons = _ground_reasons([walker, in_hand, on_back, at_feet, far_away],
                              ["person", "bottle", "backpack", "bottle", "sports ball"],
                              [1.75, 0.2, 0.45, 0.2, 0.24])
    assert reasons == [None, HELD, HELD, None, None]
    assert HELD in REASONS


def test_only_a_person_of_plausible_height_holds_things() -> None:
    """A 0.2 m "person" is a cup the detector misnamed: the ball box over it is on the
    ground, not in a hand, and is measured."""
    cup_called_person = [300.0, 300.0, 330.0, 330.0]
    ball_over_it = [302.0, 300.0, 328.0, 318.0]
    reasons = _ground_reasons([cup_called_person, ball_over_it], ["person", "sports ball"],
                              [0.2, 0.15])
    assert reasons == [IMPLAUSIBLE_HEIGHT, None]


def test_a_class_the_request_names_is_never_unmeasurable() -> None:
    """A traffic light's box never stands on the ground, so by default it has no height;
    a camera asked for traffic lights measures them, without a range check."""
    box = [[100, 300, 120, 330]]
    assert _ground_reasons(box, ["traffic light"], [0.8]) == [IMPLAUSIBLE_HEIGHT]
    named = PlausibilityRules().measuring(["person", "traffic light"])
    assert _ground_reasons(box, ["traffic light"], [0.8], named) == [None]
    assert _ground_reasons(box, ["person"], [0.3], named) == [IMPLAUSIBLE_HEIGHT]


def test_a_named_class_is_measured_end_to_end() -> None:
    profile = scene_profile(0.0).model_copy(update={"classes": None})
    f, cy, z = 1000.0, 360.0, 8.0
    foot = cy + f * 1.5 / z
    det = Detections(np.array([[600, foot - f * 0.8 / z, 620, foot]], np.float32),
                     np.array([0.5], np.float32), np.array([4], np.int64), GROUND_NAMES)
    plain = measure(det, profile, EstimateOptions(), width=1280, height=720)
    assert plain.heights.reason == (IMPLAUSIBLE_HEIGHT,)
    named = measure(det, profile, EstimateOptions(classes=["traffic light"]),
                    width=1280, height=720)
    assert named.heights.height_m[0] == pytest.approx(0.8, abs=0.02)


def _on_a_rising_street(grade: float, distances_m: list[float],
                        heights_m: list[float]) -> Detections:
    """Boxes of objects standing on a street that rises ``grade`` (m per m) away from the
    level scene camera (1.5 m over the plane at its feet, f = 1000 px, cy = 360)."""
    boxes = []
    for k, (z, h) in enumerate(zip(distances_m, heights_m, strict=True)):
        drop = 1.5 - grade * z  # the camera's height over the street there
        foot, head = 360 + 1000 * drop / z, 360 + 1000 * (drop - h) / z
        boxes.append([100 + 150 * k, head, 140 + 150 * k, foot])
    n = len(boxes)
    return Detections(np.array(boxes, np.float32), np.full(n, 0.8, np.float32),
                      np.zeros(n, np.int64), ("person",))


def test_people_on_a_street_rising_away_come_back_with_a_sigma_that_says_so() -> None:
    """A street rising 3 % away from the camera: people 8-16 m ahead stand 0.24-0.48 m
    above the camera's plane and read 2.1-2.6 m tall. With the profile saying the ground
    may lie 0.3 m off the plane 10 m ahead they are measured, each within 2σ of 1.75 m,
    the σ growing with distance; a knee-high figure stays implausible."""
    distances = [8.0, 12.0, 16.0]
    det = _on_a_rising_street(0.03, [*distances, 8.0], [1.75, 1.75, 1.75, 0.3])
    flat = scene_profile(0.0)
    plain = measure(det, flat, EstimateOptions(), width=1280, height=720)
    assert plain.heights.reason[2] == IMPLAUSIBLE_HEIGHT  # 2.57 m: no person that tall

    from app.camera.profile import Plausibility

    uneven = flat.model_copy(update={"plausibility": Plausibility(ground_sigma_m=0.3)})
    result = measure(det, uneven, EstimateOptions(), width=1280, height=720)
    h, sigma = result.heights.height_m, result.heights.height_sigma_m
    assert list(result.heights.reason[:3]) == [None, None, None]
    assert np.all(np.abs(h[:3] - 1.75) <= 2 * sigma[:3])
    assert np.all(np.diff(sigma[:3]) > 0) and np.all(h[:3] > 1.9)
    assert result.heights.reason[3] == IMPLAUSIBLE_HEIGHT
    # A flat street with the same setting: the σ is there, the heights are right.
    level = measure(_on_a_rising_street(0.0, distances, [1.75] * 3), uneven, EstimateOptions(),
                    width=1280, height=720)
    np.testing.assert_allclose(level.heights.height_m, 1.75, rtol=0.01)
    assert np.all(level.heights.height_sigma_m > 0.05)


def test_ground_sigma_must_be_a_finite_non_negative_number() -> None:
    from pydantic import ValidationError

    from app.camera.profile import Plausibility

    with pytest.raises(ValidationError, match="ground_sigma_m"):
        Plausibility(ground_sigma_m=-0.1)
    with pytest.raises(ValueError, match="ground_sigma_m"):
        PlausibilityRules(ground_sigma_m=float("nan"))

"""Labels that agree with the size: a 20 cm "person" whose runner-up is "bottle" is a bottle."""

from __future__ import annotations

import numpy as np
import pytest
from scenes import render_people, scene_profile

from app.detection.coco import COCO80
from app.detection.detector import Detector
from app.detection.types import Detections
from app.pipeline.estimate import estimate_frame, measure
from app.pipeline.labels import size_labels
from app.pipeline.options import EstimateOptions
from app.pipeline.plausibility import IMPLAUSIBLE_HEIGHT, PlausibilityRules
from app.pipeline.result_json import result_to_dict
from app.schemas import EstimateResponse

PERSON, BOTTLE, CHAIR, CAR, TRUCK, SPORTS_BALL, BIRD = (COCO80.index(n) for n in
                                     ("person", "bottle", "chair", "car", "truck",
                                      "sports ball", "bird"))
F, CY, Z, CAM_H = 1000.0, 360.0, 8.0, 1.5  # the level scene camera, 8 m ahead


def _box(x: float, height_m: float, width_px: float = 20.0) -> list[float]:
    foot = CY + F * CAM_H / Z
    return [x, foot - F * height_m / Z, x + width_px, foot]


def _detections(rows: list[tuple[list[float], list[int], list[float]]]) -> Detections:
    boxes = np.array([r[0] for r in rows], np.float32)
    top_id = np.array([r[1] for r in rows], np.int64)
    top_score = np.array([r[2] for r in rows], np.float32)
    return Detections(boxes, top_score[:, 0], top_id[:, 0], COCO80, top_id, top_score)


def _labels(ids: list[int], scores: list[float], height_m: float,
            **kwargs: object) -> tuple[str, float]:
    out = size_labels(np.array([ids]), np.array([scores]), np.array([height_m]),
                      np.array([0.005]), COCO80, PlausibilityRules(), **kwargs)  # type: ignore[arg-type]
    return COCO80[int(out.class_id[0])], float(out.label_confidence[0])


def test_a_small_person_whose_runner_up_is_a_bottle_is_a_bottle() -> None:
    label, p = _labels([PERSON, BOTTLE, CHAIR], [0.5, 0.3, 0.1], 0.21)
    assert label == "bottle" and p > 0.9
    # A 1.75 m "person" whose runner-up is "bottle" stays a person.
    assert _labels([PERSON, BOTTLE, CHAIR], [0.5, 0.3, 0.1], 1.75)[0] == "person"


def test_faint_runner_ups_and_implausible_sizes_keep_the_detector_label() -> None:
    # A knee-high cone called "person", runner-up "chair" at 0.05: not a chair.
    assert _labels([PERSON, CHAIR, BOTTLE], [0.4, 0.05, 0.02], 0.4)[0] == "person"
    # No class of the box fits 3 m: the detector's label stays (and is rejected later).
    assert _labels([PERSON, BOTTLE, CHAIR], [0.5, 0.3, 0.2], 3.0)[0] == "person"
    # A runner-up the request does not allow is never taken.
    assert _labels([PERSON, BOTTLE, CHAIR], [0.5, 0.3, 0.1], 0.21,
                   allowed=np.array([PERSON]))[0] == "person"
    # Without a height the label and the detector's score share stand.
    label, p = _labels([PERSON, BOTTLE, CHAIR], [0.6, 0.3, 0.1], float("nan"))
    assert label == "person" and p == pytest.approx(0.6)


def test_the_profile_s_ranges_shape_the_likelihood() -> None:
    tall_bottles = PlausibilityRules().with_overrides({"bottle": (1.0, 2.0)})
    out = size_labels(np.array([[PERSON, BOTTLE]]), np.array([[0.3, 0.29]]),
                      np.array([1.45]), np.array([0.01]), COCO80, tall_bottles)
    assert COCO80[int(out.class_id[0])] == "bottle"


def test_named_small_objects_are_measured_with_their_labels_in_the_json() -> None:
    profile = scene_profile(0.0).model_copy(update={"classes": None})
    det = _detections([
        (_box(300, 0.21), [PERSON, BOTTLE, CHAIR], [0.5, 0.3, 0.05]),   # a bottle
        (_box(500, 1.75, 60), [PERSON, BOTTLE, CHAIR], [0.7, 0.02, 0.01]),  # a walker
        (_box(700, 0.3), [PERSON, CHAIR, BOTTLE], [0.4, 0.05, 0.02]),   # a cone
        (_box(900, 1.6, 150), [CAR, TRUCK, PERSON], [0.6, 0.2, 0.1]),   # a car
    ])
    named = EstimateOptions(classes=["person", "bottle", "car"])
    body = result_to_dict(measure(det, profile, named, width=1280, height=720), model="m")
    EstimateResponse.model_validate(body)
    bottle, walker, cone, car = body["objects"]
    assert bottle["label"] == "bottle" and bottle["detector_label"] == "person"
    assert bottle["height_m"] == pytest.approx(0.21, abs=0.01)
    assert bottle["label_confidence"] > 0.5 and bottle["confidence"] == pytest.approx(0.5)
    assert walker["label"] == "person" and "detector_label" not in walker
    assert cone["label"] == "person" and cone["reason"] == IMPLAUSIBLE_HEIGHT
    assert car["label"] == "car" and car["height_m"] == pytest.approx(1.6, abs=0.02)
    assert body["counts"] == {"bottle": 1, "person": 1, "car": 1}
    # Not named, the bottle is still a bottle: a runner-up needs the same evidence.
    plain = result_to_dict(measure(det, profile, EstimateOptions(), width=1280, height=720),
                           model="m")
    assert plain["objects"][0]["label"] == "bottle"
    # A faint runner-up (0.2, below c0) is no bottle, named or not.
    faint = _detections([(_box(300, 0.21), [PERSON, BOTTLE, CHAIR], [0.5, 0.2, 0.05])])
    for options in (named, EstimateOptions()):
        body = result_to_dict(measure(faint, profile, options, width=1280, height=720),
                              model="m")
        assert body["objects"][0]["label"] == "person"
        assert body["objects"][0]["reason"] == IMPLAUSIBLE_HEIGHT
    # Asked for bottles only, the walker, cone and car are not reported at all.
    only = measure(det, profile, EstimateOptions(classes=["bottle"]), width=1280, height=720)
    assert only.detections.labels == ["bottle"]
    assert only.heights.height_m[0] == pytest.approx(0.21, abs=0.01)


def test_knee_high_person_like_figures_stay_rejected_when_small_classes_are_named(
    detector: Detector,
) -> None:
    """The paper-like walker scene asked for the paper's Table 1 classes: the cones the
    detector calls "person" are not turned into bottles or balls; only the walker is
    measured."""
    profile = scene_profile(4.0)
    cones = [(d, 0.3, x) for d in (5.0, 7.0, 9.0) for x in (-3.0, -1.5, 1.5, 3.0)]
    table1 = EstimateOptions(classes=["person", "bottle", "chair", "suitcase", "sports ball"])
    for lateral_m in (-2.0, 0.0, 2.0):
        frame = render_people(profile, [(8.0, 1.75, lateral_m), *cones])
        result = estimate_frame(frame, profile, detector, table1)
        measured = np.flatnonzero(np.isfinite(result.heights.height_m))
        assert [result.detections.labels[i] for i in measured] == ["person"]
        assert result.heights.height_m[measured[0]] == pytest.approx(1.75, rel=0.05)


def test_a_relabel_needs_the_evidence_a_detection_needs() -> None:
    """A runner-up becomes the label only with its own score at the detector's threshold
    c0, at least half the detector's top score, and a posterior above "none of these"."""
    # A cup called "person" 0.29 with "sports ball" 0.21 second, asked for balls: the
    # 0.21 is below c0 = 0.25, so it stays an implausible person.
    assert _labels([PERSON, SPORTS_BALL, BIRD], [0.29, 0.21, 0.18], 0.21,
                   allowed=np.array([PERSON, SPORTS_BALL]), min_score=0.25)[0] == "person"
    # A confident person (0.8) measured 0.21 m is a person whose foot is hidden, not a
    # bottle at 0.3.
    assert _labels([PERSON, BOTTLE, CHAIR], [0.8, 0.3, 0.1], 0.21)[0] == "person"
    # At the very edge of the bottle range a 0.26 bottle is less likely than junk.
    assert _labels([PERSON, BOTTLE, CHAIR], [0.5, 0.26, 0.1], 0.58)[0] == "person"
    # Strong, plausible evidence still relabels.
    assert _labels([PERSON, BOTTLE, CHAIR], [0.4, 0.3, 0.1], 0.21)[0] == "bottle"

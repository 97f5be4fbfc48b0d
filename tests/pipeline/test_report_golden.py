"""The JSON of /estimate, /stream and `mohe estimate --json` stays byte for byte the same for
the same frame: real detector boxes and MoveNet keypoints of two frames (examples/frame.jpg on
the demo camera, a KITTI frame on the KITTI mount), recorded in fixtures/report_frames.json
with the bodies they gave, measured again through every per-object path (class filter,
relabelling, plausibility, keypoints, tracking, include_implausible, no boxes at all)."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support import REPO

from app.camera.profile import CameraProfile
from app.detection.types import Detections
from app.pipeline.estimate import FrameResult, measure
from app.pipeline.keypoints import apply_keypoints, people_to_pose
from app.pipeline.options import EstimateOptions
from app.pipeline.plan import frame_options
from app.pipeline.result_json import result_to_dict
from app.pipeline.track import FrameTracker

FIXTURE = Path(__file__).parent / "fixtures" / "report_frames.json"


def profile_of(name: str) -> CameraProfile:
    body = json.loads((REPO / "calibrations" / f"{name}.json").read_text(encoding="utf-8"))
    return CameraProfile.model_validate({**body, "id": name})


def detections_of(frame: dict[str, Any]) -> Detections:
    det = frame["detections"]
    return Detections(
        np.array(det["xyxy"], np.float32).reshape(-1, 4), np.array(det["confidence"], np.float32),
        np.array(det["class_id"], np.int64), tuple(frame["class_names"]),
        np.array(det["top_class_id"], np.int64).reshape(len(det["class_id"]), -1),
        np.array(det["top_score"], np.float32).reshape(len(det["class_id"]), -1),
    )


def body_text(result: FrameResult) -> str:
    """The response body as sent, with the (run-dependent) stage times zeroed."""
    body = result_to_dict(result, model="nanodet-m")
    body["timings_ms"] = dict.fromkeys(body["timings_ms"], 0.0)
    return json.dumps(body)


Case = Callable[[dict[str, Any]], FrameResult]


def _measured(frame: dict[str, Any], **options: Any) -> FrameResult:
    profile = profile_of(frame["camera"])
    w, h = frame["size"]
    return measure(detections_of(frame), profile, EstimateOptions(**options), width=w, height=h)


def _keypoints(frame: dict[str, Any], **options: Any) -> FrameResult:
    result = _measured(frame, **options)
    rows = people_to_pose(result)
    recorded = np.array(frame["keypoints"], np.float64).reshape(-1, 17, 3)
    assert rows.tolist() == frame["pose_rows"], "the people posed are those recorded"
    settled = frame_options(profile_of(frame["camera"]), EstimateOptions(**options),
                            result.detections.class_names)
    return apply_keypoints(result, settled, rows, recorded)


def _tracked(frame: dict[str, Any], **options: Any) -> FrameResult:
    tracker = FrameTracker()
    tracker.update(_keypoints(frame, **options))
    return tracker.update(_keypoints(frame, **options))


def _with_a_small_person(frame: dict[str, Any]) -> FrameResult:
    """The frame with one more box: a "person" an eighth of the first person's height at
    the same foot, whose runner-up class is "bottle" (it is labelled a bottle)."""
    det = detections_of(frame)
    assert det.top_class_id is not None and det.top_score is not None
    names = det.class_names
    first = int(np.flatnonzero(det.class_id == names.index("person"))[0])
    x1, y1, x2, y2 = det.xyxy[first].tolist()
    small = [x2 + 5.0, y2 - (y2 - y1) / 8.0, x2 + 5.0 + (x2 - x1) / 8.0, y2]
    top = [names.index(n) for n in ("person", "bottle", "chair")]
    top = top + [0] * (det.top_class_id.shape[1] - len(top))
    scores = [0.5, 0.3, 0.1] + [0.0] * (len(top) - 3)
    grown = Detections(
        np.vstack([det.xyxy, [small]]), np.append(det.confidence, 0.5),
        np.append(det.class_id, top[0]), names,
        np.vstack([det.top_class_id, [top]]), np.vstack([det.top_score, [scores]]),
    )
    profile = profile_of(frame["camera"])
    w, h = frame["size"]
    return measure(grown, profile, EstimateOptions(), width=w, height=h)


def _empty(frame: dict[str, Any]) -> FrameResult:
    profile = profile_of(frame["camera"])
    w, h = frame["size"]
    empty = detections_of(frame)[np.zeros(len(frame["detections"]["class_id"]), np.bool_)]
    return measure(empty, profile, EstimateOptions(), width=w, height=h)


CASES: dict[str, Case] = {
    "plain": _measured,
    "implausible": lambda f: _measured(f, include_implausible=True),
    "classes": lambda f: _measured(f, classes=("person", "bottle", "car")),
    "vertical_sigma": lambda f: _measured(f, sigma_px=2.5, conf=0.4),
    "keypoints": _keypoints,
    "keypoints_implausible": lambda f: _keypoints(f, include_implausible=True),
    "tracked": _tracked,
    "relabelled": _with_a_small_person,
    "empty": _empty,
}


def bodies(frame: dict[str, Any]) -> dict[str, str]:
    """Every case's body of one recorded frame."""
    return {name: body_text(case(frame)) for name, case in CASES.items()}


def _frames() -> list[dict[str, Any]]:
    frames: list[dict[str, Any]] = json.loads(FIXTURE.read_text(encoding="utf-8"))
    return frames


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("frame", [0, 1], ids=["demo", "kitti"])
def test_the_body_of_a_recorded_frame_is_unchanged(frame: int, case: str) -> None:
    recorded = _frames()[frame]
    assert body_text(CASES[case](recorded)) == recorded["bodies"][case]


def test_the_recorded_frames_hold_what_each_case_tells_apart() -> None:
    frames = _frames()
    objects = [o for f in frames for b in f["bodies"].values() for o in json.loads(b)["objects"]]
    keys = {k for o in objects for k in o}
    assert {"detector_label", "label_confidence", "measured_from"} <= keys
    reasons = {o["reason"] for o in objects}
    assert {"implausible_height", "duplicate", None} <= reasons
    assert any(o["track_id"] is not None for o in objects)
    assert any(o["measured_from"] == "keypoints" for o in objects if "measured_from" in o)
    for frame in frames:
        assert json.loads(frame["bodies"]["empty"])["objects"] == []
    assert json.loads(frames[1]["bodies"]["plain"])["method"] == "vertical"


def test_people_from_keypoints_leave_the_other_objects_raw_heights_alone() -> None:
    """Re-measuring the people must not wipe what the first screen kept of everything else:
    a flagged object's raw height is the same with and without people=keypoints."""
    kitti = _frames()[1]
    plain = json.loads(body_text(_measured(kitti)))["objects"]
    posed = json.loads(body_text(_keypoints(kitti)))["objects"]
    flagged = [(a, b) for a, b in zip(plain, posed, strict=True)
               if a["reason"] is not None and b["measured_from"] == "box"]
    assert flagged, "the KITTI frame holds flagged objects besides its person"
    for before, after in flagged:
        assert after["height_raw_m"] == before["height_raw_m"] is not None, before["label"]

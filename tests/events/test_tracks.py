"""Track lifecycle (started, settled, ended) and the recorder's bounded history, on frames
measured by the real pipeline from boxes and tracked by the real HeightTracker."""

from __future__ import annotations

import csv
import io
from typing import Any

import numpy as np
import pytest
from scenes import scene_profile

from app.detection.coco import COCO80
from app.detection.types import Detections
from app.events.hub import EventHub
from app.events.recorder import EventRecorder
from app.events.tracks import TrackLog, tracks_csv
from app.pipeline.estimate import FrameResult, measure
from app.pipeline.options import EstimateOptions
from app.pipeline.track import FrameTracker

PERSON = COCO80.index("person")
PROFILE = scene_profile()


def _frame(boxes: list[list[float]], tracker: FrameTracker) -> FrameResult:
    detections = Detections(
        xyxy=np.array(boxes, np.float32).reshape(-1, 4), confidence=np.full(len(boxes), 0.9),
        class_id=np.full(len(boxes), PERSON), class_names=COCO80,
    )
    result = measure(detections, PROFILE, EstimateOptions(), width=1280, height=720)
    return tracker.update(result)


def _walk(n: int, rng: np.random.Generator) -> list[list[list[float]]]:
    """n frames of one person box with ±1 px jitter on every edge."""
    base = np.array([600.0, 260.0, 680.0, 520.0])
    return [[(base + rng.normal(0, 1.0, 4)).tolist()] for _ in range(n)]


def test_started_settled_ended() -> None:
    tracker = FrameTracker(max_missed=2)
    log = TrackLog("scene", "stream-1", max_missed=2)
    events: list[dict[str, Any]] = []
    frames = _walk(8, np.random.default_rng(0)) + [[]] * 3
    for t, boxes in enumerate(frames):
        new, _ = log.update(_frame(boxes, tracker), float(t))
        events += new
    kinds = [e["event"] for e in events]
    assert kinds == ["started", "settled", "ended"]
    started, settled, ended = events
    assert started["time"] == 0.0 and started["label"] == "person"
    assert settled["time"] == 4.0 and settled["measured_frames"] == 5  # settle_frames
    assert 1.0 < settled["height_m"] < 2.5
    assert 0 < settled["height_sigma_m"] <= 0.05
    # ended once missing for more frames than the tracker keeps a track (2): at frame 10
    assert ended["time"] == 10.0 and ended["frames"] == 8 and ended["last_time"] == 7.0
    assert ended["settled"] and ended["ended"]
    assert log.open == {}


def test_a_scattered_track_does_not_settle() -> None:
    tracker = FrameTracker()
    log = TrackLog("scene", "s")
    rng = np.random.default_rng(1)
    events = []
    for t in range(8):
        top = 260.0 + rng.uniform(-60, 60)  # the head edge jumps by up to 60 px
        new, _ = log.update(_frame([[600.0, top, 680.0, 520.0]], tracker), float(t))
        events += new
    assert [e["event"] for e in events] == ["started"]
    record = next(iter(log.open.values()))
    assert record.height_sigma_m is not None and record.height_sigma_m > 0.05


def test_close_ends_open_tracks_and_history_is_bounded() -> None:
    hub = EventHub()
    published: list[dict[str, Any]] = []
    hub.add_sink(published.append)
    recorder = EventRecorder(hub, history=2)
    rng = np.random.default_rng(2)
    for stream in ("a", "b", "c"):
        tracker = FrameTracker()
        for t, boxes in enumerate(_walk(3, rng)):
            recorder.track("scene", stream, _frame(boxes, tracker), time_s=float(t))
        recorder.end_stream("scene", stream)
    ended = [e for e in published if e["type"] == "track" and e["event"] == "ended"]
    assert [e["stream"] for e in ended] == ["a", "b", "c"]
    kept = recorder.tracks("scene")
    assert [t["stream"] for t in kept] == ["c", "b"]  # the last 2, newest first
    csv_text = tracks_csv(kept)
    assert csv_text.splitlines()[0].startswith("camera,stream,track_id,label,frames")
    assert len(csv_text.splitlines()) == 3


@pytest.mark.parametrize("boxes", [[], [[600.0, 260.0, 680.0, 520.0]]])
def test_untracked_results_make_no_track_events(boxes: list[list[float]]) -> None:
    detections = Detections(
        xyxy=np.array(boxes, np.float32).reshape(-1, 4), confidence=np.full(len(boxes), 0.9),
        class_id=np.full(len(boxes), PERSON), class_names=COCO80,
    )
    result = measure(detections, PROFILE, EstimateOptions(), width=1280, height=720)
    assert TrackLog("scene", "estimate").update(result, 0.0) == ([], [])


def _recorded(frames: list[list[list[float]]]) -> tuple[EventRecorder, list[dict[str, Any]]]:
    """The frames fed through a recorded default tracker, as the server's streams are;
    the stream then ends. Returns the recorder and the track events it published."""
    hub = EventHub()
    published: list[dict[str, Any]] = []
    hub.add_sink(published.append)
    recorder = EventRecorder(hub)
    tracker = recorder.wrap(FrameTracker(), "scene", "stream-1")
    detections_of = [
        Detections(xyxy=np.array(b, np.float32).reshape(-1, 4),
                   confidence=np.full(len(b), 0.9), class_id=np.full(len(b), PERSON),
                   class_names=COCO80)
        for b in frames
    ]
    for detections in detections_of:
        # The wrapper reports each tracked frame to the recorder.
        tracker.update(measure(detections, PROFILE, EstimateOptions(), width=1280, height=720))
    recorder.end_stream("scene", "stream-1")
    return recorder, [e for e in published if e["type"] == "track"]


def test_rejected_objects_are_in_no_track_and_no_event() -> None:
    # A "person" box reaching the top of the frame reads over 3 m: implausible, so it
    # belongs to no track; the walker beside it is track 1.
    tall = [900.0, 0.0, 1000.0, 520.0]
    frames = [[*box, tall] for box in _walk(6, np.random.default_rng(3))]
    recorder, events = _recorded(frames)
    ids = {t["track_id"] for t in recorder.tracks("scene")}
    assert ids == {1}
    assert {e["track_id"] for e in events} == {1}
    assert [e["event"] for e in events] == ["started", "settled", "ended"]


def test_a_track_the_tracker_keeps_through_a_gap_is_one_record() -> None:
    # Gone for 8 frames, fewer than the default tracker keeps a track: one track, one
    # record, one started and one ended event.
    rng = np.random.default_rng(4)
    frames = _walk(3, rng) + [[]] * 8 + _walk(3, rng)
    recorder, events = _recorded(frames)
    (record,) = recorder.tracks("scene")
    assert record["track_id"] == 1 and record["frames"] == 6
    assert [e["event"] for e in events if e["event"] != "settled"] == ["started", "ended"]


def test_the_log_of_a_tracker_ends_tracks_when_the_tracker_forgets_them() -> None:
    assert TrackLog.for_tracker("scene", "s", FrameTracker(max_missed=3)).max_missed == 3
    assert TrackLog.for_tracker("scene", "s", object()).max_missed == FrameTracker().max_missed


def test_tracks_csv_neutralises_formula_text_and_keeps_numbers() -> None:
    row = {
        "camera": "=HYPERLINK(\"http://x\")", "stream": "+stream", "track_id": -1,
        "label": "@SUM(A1)", "frames": 3, "measured_frames": 2, "first_time": -1.5,
        "last_time": 2.0, "height_m": -0.25, "height_sigma_m": None, "settled": False,
        "ended": True,
    }
    tabbed = {**row, "camera": "\tcam", "stream": "\r-1", "label": "-person"}
    plain = {**row, "camera": "door", "stream": "stream-1", "label": "person"}
    lines = list(csv.reader(io.StringIO(tracks_csv([row, tabbed, plain]), newline="")))
    header, first, second, third = lines
    cells = dict(zip(header, first, strict=True))
    assert cells["camera"] == "'=HYPERLINK(\"http://x\")"
    assert (cells["stream"], cells["label"]) == ("'+stream", "'@SUM(A1)")
    # Numbers stay numbers, minus sign and all.
    assert (cells["track_id"], cells["first_time"], cells["height_m"]) == ("-1", "-1.5", "-0.25")
    assert cells["height_sigma_m"] == "" and cells["settled"] == "false"
    assert second[:2] == ["'\tcam", "'\r-1"] and second[3] == "'-person"
    assert third[:2] == ["door", "stream-1"] and third[3] == "person"

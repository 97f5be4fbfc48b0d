"""From measured frames to events and history: one `EventRecorder` per service.

* Every measured frame of a registered camera (pulled sources, /stream, /estimate) reaches
  `EventRecorder.listener` (a `MeasureService` listener): it publishes a ``frame`` summary
  (``latest.jpg`` is drawn from the web UI's `LatestFrames`, another listener).
* Every tracked stream's tracker is wrapped by `EventRecorder.tracking`: each update feeds
  that stream's `TrackLog`, which publishes the ``track`` events; when the stream ends (its
  tracker is released) its open tracks end.
* The last ``history`` ended tracks of each camera are kept for ``/cameras/{id}/tracks``.

Memory per camera is bounded: ``history`` track records and the open tracks of its live
streams.
"""

from __future__ import annotations

import itertools
import threading
import time
import weakref
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from app.events.hub import EventHub
from app.events.tracks import SettleRule, TrackLog, TrackRecord, tracker_retention
from app.pipeline.estimate import FrameResult
from app.tracking.defaults import DEFAULT_MAX_MISSED

if TYPE_CHECKING:
    from app.camera.profile import CameraProfile
    from app.pipeline.camera_registry import CameraEntry
    from app.pipeline.frame_service import Measured, TrackerLike

@dataclass
class CameraHistory:
    """One camera's recent tracks, open track logs and measured-frame count."""

    ended: deque[TrackRecord]
    logs: dict[str, TrackLog] = field(default_factory=dict)
    seq: int = 0


class RecordedTracker:
    """A stream's tracker whose every update also feeds the recorder (same interface)."""

    def __init__(self, inner: TrackerLike, recorder: EventRecorder, camera: str,
                 stream: str) -> None:
        self.inner = inner
        self.camera = camera
        self.stream = stream
        self._recorder = recorder
        self.max_missed = tracker_retention(inner)
        weakref.finalize(self, recorder.end_stream, camera, stream)

    def update(self, result: FrameResult) -> FrameResult:
        tracked = self.inner.update(result)
        self._recorder.track(self.camera, self.stream, tracked, max_missed=self.max_missed)
        return tracked


class EventRecorder:
    """Turns measured frames into events on ``hub`` and per-camera history.

    history: ended tracks kept per camera (the oldest are forgotten first).
    """

    def __init__(
        self, hub: EventHub, *, history: int = 200, rule: SettleRule | None = None
    ) -> None:
        if history < 1:
            raise ValueError(f"history must be ≥ 1 track, got {history}")
        self.hub = hub
        self.history = history
        self.rule = rule or SettleRule()
        self._cameras: dict[str, CameraHistory] = {}
        self._lock = threading.Lock()
        self._streams = itertools.count(1)

    def _camera(self, camera: str) -> CameraHistory:
        entry = self._cameras.get(camera)
        if entry is None:
            entry = CameraHistory(ended=deque(maxlen=self.history))
            self._cameras[camera] = entry
        return entry

    # -- feeding --------------------------------------------------------------------------

    def tracking(
        self, factory: Callable[[CameraProfile], TrackerLike]
    ) -> Callable[[CameraProfile], TrackerLike]:
        """A tracker factory whose trackers report to this recorder, as ``stream-N``."""

        def make(profile: CameraProfile) -> TrackerLike:
            return self.wrap(factory(profile), profile.id, f"stream-{next(self._streams)}")

        return make

    def wrap(self, tracker: TrackerLike, camera: str, stream: str) -> RecordedTracker:
        """``tracker`` reporting its tracks as ``stream`` of ``camera``."""
        return RecordedTracker(tracker, self, camera, stream)

    def listener(self, entry: CameraEntry, measured: Measured) -> None:
        """The `MeasureService` listener: a frame summary per measured frame, named by the
        stream the service says it belongs to (``estimate`` for a lone frame)."""
        result = measured.result
        stream = measured.stream or "estimate"
        now = time.time()
        with self._lock:
            history = self._camera(entry.id)
            history.seq += 1
            seq = history.seq
        self.hub.publish(_frame_summary(entry.id, stream, seq, now, result, entry.fps_recent()))

    def track(self, camera: str, stream: str, result: FrameResult, *,
              max_missed: int = DEFAULT_MAX_MISSED, time_s: float | None = None) -> None:
        """One tracked frame of ``stream``: its track events, ended tracks into history."""
        now = time.time() if time_s is None else time_s
        with self._lock:
            history = self._camera(camera)
            log = history.logs.get(stream)
            if log is None:
                log = TrackLog(camera, stream, max_missed=max_missed, rule=self.rule)
                history.logs[stream] = log
            events, ended = log.update(result, now)
            history.ended.extend(ended)
        for event in events:
            self.hub.publish(event)

    def end_stream(self, camera: str, stream: str) -> None:
        """``stream`` of ``camera`` ended: its open tracks end."""
        with self._lock:
            history = self._cameras.get(camera)
            log = history.logs.pop(stream, None) if history is not None else None
            if history is None or log is None:
                return
            events, ended = log.close(time.time())
            history.ended.extend(ended)
        for event in events:
            self.hub.publish(event)

    def forget(self, camera: str) -> None:
        """The camera was removed: end its streams and drop its history."""
        with self._lock:
            streams = list(self._cameras[camera].logs) if camera in self._cameras else []
        for stream in streams:
            self.end_stream(camera, stream)
        with self._lock:
            self._cameras.pop(camera, None)

    # -- reading --------------------------------------------------------------------------

    def tracks(self, camera: str) -> list[dict[str, Any]]:
        """The camera's open tracks (latest seen first), then its ended ones (latest ended
        first), as JSON."""
        with self._lock:
            history = self._cameras.get(camera)
            if history is None:
                return []
            live = [r for log in history.logs.values() for r in log.open.values()]
            records = sorted(live, key=lambda r: r.last_time_s, reverse=True)
            records += reversed(history.ended)  # the last to end first
            return [r.as_dict() for r in records]


def _frame_summary(
    camera: str, stream: str, seq: int, time_s: float, result: FrameResult, fps: float
) -> dict[str, Any]:
    labels = result.detections.labels
    measured = result.heights.in_roi & np.isfinite(result.heights.height_m)
    return {
        "type": "frame",
        "camera": camera,
        "stream": stream,
        "seq": seq,
        "time": round(time_s, 3),
        "width": result.width,
        "height": result.height,
        "objects": len(labels),
        "measured": int(np.count_nonzero(measured)),
        "counts": dict(Counter(labels)),
        "fps": fps,
        "total_ms": round(result.timings_ms.get("total", 0.0), 3),
    }

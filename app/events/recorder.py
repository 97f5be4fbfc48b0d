"""From measured frames to events and history: one `EventRecorder` per service.

For every measured frame of every camera (pulled sources, /stream, /estimate) it publishes a
``frame`` summary, and, for tracked streams, the ``track`` events of its `TrackLog`; it keeps
the last ``history`` ended tracks of each camera and the latest frame with its result (for
``latest.jpg``, drawn only when asked). Memory per camera is bounded: ``history`` track
records, the open tracks of its live streams, and one decoded frame.
"""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from app.events.hub import EventHub
from app.events.tracks import SettleRule, TrackLog, TrackRecord
from app.pipeline.estimate import FrameResult


@dataclass
class CameraHistory:
    """One camera's recent tracks, open track logs and latest frame."""

    ended: deque[TrackRecord]
    logs: dict[str, TrackLog] = field(default_factory=dict)
    seq: int = 0
    latest_bgr: npt.NDArray[np.uint8] | None = None
    latest_result: FrameResult | None = None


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

    def _camera(self, camera: str) -> CameraHistory:
        entry = self._cameras.get(camera)
        if entry is None:
            entry = CameraHistory(ended=deque(maxlen=self.history))
            self._cameras[camera] = entry
        return entry

    def observe(
        self,
        camera: str,
        result: FrameResult,
        *,
        stream: str,
        bgr: npt.NDArray[np.uint8] | None = None,
        fps: float | None = None,
        max_missed: int = 5,
        time_s: float | None = None,
    ) -> None:
        """One measured frame of ``camera`` from ``stream`` (``source``, ``stream-N``,
        ``estimate``); ``bgr`` the frame (H, W, 3) it was measured on, for latest.jpg."""
        now = time.time() if time_s is None else time_s
        with self._lock:
            history = self._camera(camera)
            history.seq += 1
            seq = history.seq
            if bgr is not None:
                history.latest_bgr, history.latest_result = bgr, result
            events: list[dict[str, Any]] = []
            if result.track_id is not None:
                log = history.logs.get(stream)
                if log is None:
                    log = TrackLog(camera, stream, max_missed=max_missed, rule=self.rule)
                    history.logs[stream] = log
                events, ended = log.update(result, now)
                history.ended.extend(ended)
        self.hub.publish(_frame_summary(camera, stream, seq, now, result, fps))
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
        for stream in list(self._cameras.get(camera, CameraHistory(deque())).logs):
            self.end_stream(camera, stream)
        with self._lock:
            self._cameras.pop(camera, None)

    def tracks(self, camera: str) -> list[dict[str, Any]]:
        """The camera's open tracks then its recent ended ones, newest first, as JSON."""
        with self._lock:
            history = self._cameras.get(camera)
            if history is None:
                return []
            live = [r for log in history.logs.values() for r in log.open.values()]
            records = sorted(live, key=lambda r: r.last_time_s, reverse=True)
            records += sorted(history.ended, key=lambda r: r.last_time_s, reverse=True)
            return [r.as_dict() for r in records]

    def latest_frame(self, camera: str) -> tuple[npt.NDArray[np.uint8], FrameResult] | None:
        """The last frame measured for ``camera`` and its result, if any."""
        with self._lock:
            history = self._cameras.get(camera)
            if history is None or history.latest_bgr is None or history.latest_result is None:
                return None
            return history.latest_bgr, history.latest_result


def _frame_summary(
    camera: str, stream: str, seq: int, time_s: float, result: FrameResult, fps: float | None
) -> dict[str, Any]:
    labels = result.detections.labels
    measured = result.heights.in_roi & np.isfinite(result.heights.height_m)
    return {
        "type": "frame",
        "camera": camera,
        "stream": stream,
        "seq": seq,
        "time": round(time_s, 3),
        "objects": len(labels),
        "measured": int(np.count_nonzero(measured)),
        "counts": dict(Counter(labels)),
        "fps": fps,
        "total_ms": round(result.timings_ms.get("total", 0.0), 3),
    }

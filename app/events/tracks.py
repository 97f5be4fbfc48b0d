"""Track lifecycle from a stream of tracked frames: started, height settled, ended.

`HeightTracker` gives every box a ``track_id`` and the track's robust height so far. A
`TrackLog` (one per tracked stream) watches those results and tells when a track starts,
when its height has settled, and when it ends; it also keeps what a history needs (first
and last time, frames, the settled height and its σ).

σ of a track height: the larger of the scatter of its per-frame heights (1.4826·MAD/√n,
robust to a few bad boxes) and what the per-frame pixel noise alone allows
(1/√Σ σᵢ⁻²); a single frame's σ is HE-Net's ``height_sigma_m``.

A height *settles* once the track has at least ``settle_frames`` measured heights and its σ
is at most ``settle_sigma_m`` or ``settle_fraction`` of the height, whichever is larger.
A track *ends* once it has been missing for more frames than the tracker keeps it
(``max_missed``, read from the tracker by `TrackLog.for_tracker`, so one tracker id is one
track, never two), or when its stream ends. Objects in no track (track id −1: those the
plausibility screen rejected) start, continue and end nothing.
"""

from __future__ import annotations

import csv
import io
import math
from collections import Counter, deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from app.pipeline.estimate import FrameResult
from app.tracking.defaults import DEFAULT_MAX_MISSED

#: Most recent per-frame heights a live track keeps for its σ (a few kB per track).
_KEPT_HEIGHTS = 120
_MAD_TO_SIGMA = 1.4826
_MIN_FRAME_SIGMA_M = 0.01


@dataclass
class TrackRecord:
    """One track of one stream; times are epoch seconds, heights metres."""

    camera: str
    stream: str
    track_id: int
    first_time_s: float
    last_time_s: float
    frames: int = 0
    measured: int = 0
    height_m: float | None = None
    height_sigma_m: float | None = None
    settled: bool = False
    settled_time_s: float | None = None
    ended: bool = False
    missed: int = 0
    _labels: Counter[str] = field(default_factory=Counter)
    _heights: deque[float] = field(default_factory=lambda: deque(maxlen=_KEPT_HEIGHTS))
    _sigmas: deque[float] = field(default_factory=lambda: deque(maxlen=_KEPT_HEIGHTS))

    @property
    def label(self) -> str:
        """The class this track was detected as most often."""
        return self._labels.most_common(1)[0][0] if self._labels else ""

    def sigma(self) -> float | None:
        """σ of the track height in metres (module docstring), None before any height."""
        n = len(self._heights)
        if n == 0:
            return None
        heights = np.fromiter(self._heights, np.float64, n)
        sigmas = np.maximum(np.fromiter(self._sigmas, np.float64, n), _MIN_FRAME_SIGMA_M)
        noise = 1.0 / math.sqrt(float(np.sum(sigmas ** -2.0)))
        if n < 2:
            return float(sigmas[0])
        scatter = _MAD_TO_SIGMA * float(np.median(np.abs(heights - np.median(heights))))
        return max(scatter / math.sqrt(n), noise)

    def as_dict(self) -> dict[str, Any]:
        """The JSON form of /cameras/{id}/tracks and of track events."""
        return {
            "camera": self.camera,
            "stream": self.stream,
            "track_id": self.track_id,
            "label": self.label,
            "frames": self.frames,
            "measured_frames": self.measured,
            "first_time": round(self.first_time_s, 3),
            "last_time": round(self.last_time_s, 3),
            "height_m": _rounded(self.height_m),
            "height_sigma_m": _rounded(self.height_sigma_m),
            "settled": self.settled,
            "ended": self.ended,
        }


#: The columns of a track table (CSV), the keys of `TrackRecord.as_dict` in order.
TRACK_COLUMNS = ("camera", "stream", "track_id", "label", "frames", "measured_frames",
                 "first_time", "last_time", "height_m", "height_sigma_m", "settled", "ended")


#: A text cell starting with one of these is a formula to a spreadsheet (or, for tab and
#: CR, hides one behind whitespace).
_FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")


def tracks_csv(tracks: Iterable[dict[str, Any]]) -> str:
    """Track dicts (`TrackRecord.as_dict`) as CSV text (RFC 4180, CRLF rows) with a
    header; empty cells for unknown heights, ``true``/``false`` for flags.

    Text cells (camera, stream, label: strings) that a spreadsheet would run as a formula
    (starting with ``=``, ``+``, ``-``, ``@``, tab or CR) get a leading ``'``, which the
    spreadsheet shows as text; numbers are written as numbers, so a ``-1.5`` stays a
    number a spreadsheet can add up. Numbers are never neutralised: they come from the
    service, never from a client, and a number cell cannot hold a formula."""
    out = io.StringIO()
    # CRLF rows (RFC 4180): the writer then quotes a cell holding either CR or LF.
    writer = csv.writer(out, lineterminator="\r\n")
    writer.writerow(TRACK_COLUMNS)
    for track in tracks:
        writer.writerow([_csv_cell(track[c]) for c in TRACK_COLUMNS])
    return out.getvalue()


def _csv_cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return "'" + value if value.startswith(_FORMULA_STARTS) else value
    return str(value)


def _rounded(value: float | None) -> float | None:
    return None if value is None or not math.isfinite(value) else round(value, 4)


@dataclass(frozen=True)
class SettleRule:
    """When a track height counts as settled (module docstring)."""

    settle_frames: int = 5
    settle_sigma_m: float = 0.05
    settle_fraction: float = 0.03

    def settled(self, record: TrackRecord) -> bool:
        sigma, height = record.height_sigma_m, record.height_m
        if record.measured < self.settle_frames or sigma is None or height is None:
            return False
        return sigma <= max(self.settle_sigma_m, self.settle_fraction * height)


def tracker_retention(tracker: object) -> int:
    """Frames ``tracker`` keeps a track without a detection (its ``max_missed``; the
    default tracker's for one that does not say)."""
    retention = getattr(tracker, "max_missed", DEFAULT_MAX_MISSED)
    return int(retention)


class TrackLog:
    """Lifecycle of the tracks of one stream (one tracker). Not thread-safe.

    camera: the camera id; stream: which stream of it (``source``, ``stream-3``, …);
    max_missed: frames a track may be missing before it ends (the tracker's own).
    """

    def __init__(
        self, camera: str, stream: str, *, max_missed: int = DEFAULT_MAX_MISSED,
        rule: SettleRule = SettleRule(),
    ) -> None:
        if max_missed < 0:
            raise ValueError(f"max_missed must be ≥ 0 frames, got {max_missed}")
        self.camera = camera
        self.stream = stream
        self.max_missed = max_missed
        self.rule = rule
        self.open: dict[int, TrackRecord] = {}

    @classmethod
    def for_tracker(
        cls, camera: str, stream: str, tracker: object, *, rule: SettleRule = SettleRule()
    ) -> TrackLog:
        """The log of ``tracker``'s stream, ending tracks when the tracker forgets them."""
        return cls(camera, stream, max_missed=tracker_retention(tracker), rule=rule)

    def update(self, result: FrameResult, time_s: float) -> tuple[list[dict[str, Any]],
                                                                  list[TrackRecord]]:
        """Fold in one tracked frame taken at ``time_s`` (epoch s).

        Returns the track events it caused (JSON objects, ``event`` = started / settled /
        ended) and the records of the tracks that ended.
        """
        events: list[dict[str, Any]] = []
        if result.track_id is None:
            return events, []
        h = result.heights
        track_heights = result.track_height_m
        labels = result.detections.labels
        measured = h.in_roi & np.isfinite(h.height_m)
        seen: set[int] = set()
        for i, tid in enumerate(result.track_id.tolist()):
            if tid < 0:  # in no track: rejected by the plausibility screen
                continue
            record = self.open.get(tid)
            if record is None:
                record = TrackRecord(self.camera, self.stream, tid, time_s, time_s)
                self.open[tid] = record
                record._labels[labels[i]] += 1
                events.append(self._event("started", record, time_s))
            else:
                record._labels[labels[i]] += 1
            seen.add(tid)
            record.frames += 1
            record.missed = 0
            record.last_time_s = time_s
            if bool(measured[i]):
                record.measured += 1
                record._heights.append(float(h.height_m[i]))
                record._sigmas.append(float(h.height_sigma_m[i]))
            if track_heights is not None and math.isfinite(float(track_heights[i])):
                record.height_m = float(track_heights[i])
                record.height_sigma_m = record.sigma()
            if not record.settled and self.rule.settled(record):
                record.settled, record.settled_time_s = True, time_s
                events.append(self._event("settled", record, time_s))
        ended: list[TrackRecord] = []
        for tid, record in list(self.open.items()):
            if tid in seen:
                continue
            record.missed += 1
            if record.missed > self.max_missed:
                ended.append(self._end(tid))
        events.extend(self._event("ended", r, time_s) for r in ended)
        return events, ended

    def close(self, time_s: float) -> tuple[list[dict[str, Any]], list[TrackRecord]]:
        """The stream ended: every open track ends."""
        ended = [self._end(tid) for tid in list(self.open)]
        return [self._event("ended", r, time_s) for r in ended], ended

    def _end(self, tid: int) -> TrackRecord:
        record = self.open.pop(tid)
        record.ended = True
        return record

    def _event(self, kind: str, record: TrackRecord, time_s: float) -> dict[str, Any]:
        return {"type": "track", "event": kind, "time": round(time_s, 3), **record.as_dict()}

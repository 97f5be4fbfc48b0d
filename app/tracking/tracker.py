"""An IoU/centroid tracker that gives each object a stable id and a robust height.

Per-frame heights of one physical object scatter with the detector's box jitter (a box
edge a few pixels off moves the foot point and so the depth); the object's height does
not change. The tracker associates boxes across frames and returns, beside each per-frame
height, the running median of that track's last ``window`` measured heights, which a
single bad frame (a cut-off box, a merged box) cannot move far.

Association, per frame (all steps vectorised over tracks × boxes):
1. predict each track's box one frame ahead with its smoothed velocity (constant velocity,
   which keeps ids apart when two objects cross);
2. pair predicted boxes with detections of the same class group by IoU ≥ ``iou_threshold``,
   best first;
3. pair what is left by centroid distance, at most ``centroid_gate`` times the predicted
   box's diagonal (small, fast objects whose boxes no longer overlap);
4. start a track for every unpaired detection; forget a track missed ``max_missed``
   frames in a row.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from app.tracking.association import box_iou, greedy_match

if TYPE_CHECKING:
    from app.pipeline.estimate import FrameResult

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

# COCO vehicle classes one object flips between from frame to frame (a van is "car" in one
# frame and "truck" in the next); they share tracks. Other classes only pair with themselves.
DEFAULT_CLASS_GROUPS: Mapping[str, str] = {"truck": "car", "bus": "car"}


class HeightTracker:
    """Tracks of one camera stream; feed its frames in order. Not thread-safe: one per stream.

    iou_threshold: least IoU between a predicted track box and a detection to pair them.
    centroid_gate: greatest centroid distance, in predicted-box diagonals, for the fallback.
    max_missed: frames a track survives without a detection (it coasts on its velocity).
    window: how many of a track's most recent measured heights its median uses.
    class_groups: class name -> group name; classes of one group may share a track.
    """

    def __init__(
        self,
        *,
        iou_threshold: float = 0.3,
        centroid_gate: float = 0.5,
        max_missed: int = 5,
        window: int = 15,
        class_groups: Mapping[str, str] = DEFAULT_CLASS_GROUPS,
    ) -> None:
        if not 0.0 < iou_threshold <= 1.0:
            raise ValueError(f"iou_threshold must lie in (0, 1], got {iou_threshold}")
        if centroid_gate < 0.0:
            raise ValueError(f"centroid_gate must be ≥ 0, got {centroid_gate}")
        if max_missed < 0 or window < 1:
            raise ValueError(f"need max_missed ≥ 0 and window ≥ 1, got {max_missed}, {window}")
        self.iou_threshold = iou_threshold
        self.centroid_gate = centroid_gate
        self.max_missed = max_missed
        self.window = window
        self.class_groups = dict(class_groups)
        self._next_id = 1
        # Track state, T rows: box (T, 4) px, velocity (T, 4) px/frame, id (T,), group (T,),
        # frames missed in a row (T,), times paired (T,), and a ring buffer of measured
        # heights (T, window) m.
        self._box = np.zeros((0, 4), np.float64)
        self._velocity = np.zeros((0, 4), np.float64)
        self._id = np.zeros(0, np.int64)
        self._group = np.zeros(0, dtype=object)
        self._missed = np.zeros(0, np.int64)
        self._pairings = np.zeros(0, np.int64)
        self._heights = np.zeros((0, window), np.float64)
        self._count = np.zeros(0, np.int64)

    def __len__(self) -> int:
        """Number of live tracks (including coasting ones)."""
        return int(self._id.size)

    def update(self, result: FrameResult) -> FrameResult:
        """The next frame of this stream -> a copy with ``track_id`` and ``track_height_m``.

        Only heights of boxes whose foot lies in the ROI and that are finite enter a track.
        """
        names = result.detections.labels
        valid = result.heights.in_roi & np.isfinite(result.heights.height_m)
        track_id, track_height = self.step(
            result.detections.xyxy, names, result.heights.height_m, valid
        )
        return dataclasses.replace(result, track_id=track_id, track_height_m=track_height)

    def step(
        self,
        xyxy: npt.ArrayLike,
        class_names: list[str] | tuple[str, ...],
        height_m: npt.ArrayLike,
        valid: npt.ArrayLike,
    ) -> tuple[I64, F64]:
        """Advance one frame.

        xyxy: (N, 4) boxes in px; class_names: N class names; height_m: (N,) per-frame
        heights in metres; valid: (N,) bool, which heights may enter their track.
        Returns (N,) int64 track ids and (N,) float64 track heights (NaN until the track
        has a valid height).
        """
        boxes = np.asarray(xyxy, dtype=np.float64).reshape(-1, 4)
        heights = np.asarray(height_m, dtype=np.float64).reshape(-1)
        ok = np.asarray(valid, dtype=np.bool_).reshape(-1) & np.isfinite(heights)
        n = boxes.shape[0]
        if len(class_names) != n or heights.shape != (n,) or ok.shape != (n,):
            raise ValueError(
                f"need one class name, height and valid flag per box: {n} boxes, "
                f"{len(class_names)} names, {heights.shape[0]} heights, {ok.shape[0]} flags"
            )
        groups = np.array([self.class_groups.get(c, c) for c in class_names], dtype=object)
        track_of_box = self._associate(boxes, groups)

        matched = track_of_box >= 0
        rows = track_of_box[matched]
        gap = self._missed[rows] + 1
        step_velocity = (boxes[matched] - self._box[rows]) / gap[:, None]
        # A track's first pairing sets its velocity; later ones smooth out box jitter.
        first_pair = (self._pairings[rows] == 0)[:, None]
        self._velocity[rows] = np.where(
            first_pair, step_velocity, 0.5 * self._velocity[rows] + 0.5 * step_velocity
        )
        self._box[rows] = boxes[matched]
        self._missed[rows] = 0
        self._pairings[rows] += 1
        self._push_heights(rows[ok[matched]], heights[matched & ok])

        # Unpaired tracks coast; the ones missed too long are dropped (rows renumbered).
        missed = np.ones(len(self), np.bool_)
        missed[rows] = False
        self._box[missed] += self._velocity[missed]
        self._missed[missed] += 1
        keep = self._missed <= self.max_missed
        track_of_box[matched] = (np.cumsum(keep) - 1)[rows]
        self._keep(keep)

        new = ~matched
        first = len(self)
        self._add_tracks(boxes[new], groups[new])
        track_of_box[new] = np.arange(first, first + int(new.sum()))
        self._push_heights(track_of_box[new & ok], heights[new & ok])

        ids = self._id[track_of_box] if n else np.zeros(0, np.int64)
        return ids.astype(np.int64), self._track_heights(track_of_box)

    def _associate(self, boxes: F64, groups: npt.NDArray[np.object_]) -> I64:
        """(N,) index of the live track each box continues, -1 for a new object."""
        track_of_box = np.full(boxes.shape[0], -1, np.int64)
        if len(self) == 0 or boxes.shape[0] == 0:
            return track_of_box
        predicted = self._box + self._velocity
        same = self._group[:, None] == groups[None, :]
        iou = np.where(same, box_iou(predicted, boxes), -np.inf)
        rows, cols = greedy_match(iou, self.iou_threshold)
        track_of_box[cols] = rows

        free_track = np.ones(len(self), np.bool_)
        free_track[rows] = False
        free_box = track_of_box < 0
        centre_t = (predicted[:, :2] + predicted[:, 2:]) / 2.0
        centre_b = (boxes[:, :2] + boxes[:, 2:]) / 2.0
        diagonal = np.hypot(predicted[:, 2] - predicted[:, 0], predicted[:, 3] - predicted[:, 1])
        distance = np.linalg.norm(centre_t[:, None, :] - centre_b[None, :, :], axis=2)
        with np.errstate(divide="ignore", invalid="ignore"):
            closeness = -distance / diagonal[:, None]
        allowed = same & free_track[:, None] & free_box[None, :] & np.isfinite(closeness)
        rows, cols = greedy_match(np.where(allowed, closeness, -np.inf), -self.centroid_gate)
        track_of_box[cols] = rows
        return track_of_box

    def _push_heights(self, rows: I64, heights: F64) -> None:
        """Append heights (K,) in metres to the ring buffers of tracks ``rows`` (K,), unique."""
        self._heights[rows, self._count[rows] % self.window] = heights
        self._count[rows] += 1

    def _track_heights(self, rows: I64) -> F64:
        """(K,) median of each track's buffered heights, NaN for a track with none yet."""
        out = np.full(rows.shape[0], np.nan)
        has = self._count[rows] > 0
        if has.any():
            out[has] = np.nanmedian(self._heights[rows[has]], axis=1)
        return out

    def _keep(self, keep: npt.NDArray[np.bool_]) -> None:
        self._box = self._box[keep]
        self._velocity = self._velocity[keep]
        self._id = self._id[keep]
        self._group = self._group[keep]
        self._missed = self._missed[keep]
        self._pairings = self._pairings[keep]
        self._heights = self._heights[keep]
        self._count = self._count[keep]

    def _add_tracks(self, boxes: F64, groups: npt.NDArray[np.object_]) -> None:
        k = boxes.shape[0]
        self._box = np.concatenate([self._box, boxes])
        self._velocity = np.concatenate([self._velocity, np.zeros((k, 4))])
        self._id = np.concatenate([self._id, np.arange(self._next_id, self._next_id + k)])
        self._next_id += k
        self._group = np.concatenate([self._group, groups])
        self._missed = np.concatenate([self._missed, np.zeros(k, np.int64)])
        self._pairings = np.concatenate([self._pairings, np.zeros(k, np.int64)])
        self._heights = np.concatenate([self._heights, np.full((k, self.window), np.nan)])
        self._count = np.concatenate([self._count, np.zeros(k, np.int64)])

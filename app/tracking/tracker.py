"""An IoU/centroid tracker that gives each object a stable id and a robust height.

Per-frame heights of one physical object scatter with the detector's box jitter (a box
edge a few pixels off moves the foot point and so the depth); the object's height does
not change. The tracker associates boxes across frames and returns, beside each per-frame
height, the track's best height so far: a σ-weighted Huber estimate over its last
``history`` measured heights (:mod:`app.tracking.robust`), or their plain median.

Why weighted: a per-frame height has two errors. Pixel noise on foot and head (HE-Net's
``height_sigma_m``) and the ground model's: a ground pitch error δθ moves the horizon, and
the height's relative error is about z·δθ/H (z the foot's distance, H the camera height),
so its absolute error is about h·z·δθ/H. Per frame

    σ² = height_sigma_m² + (h · z · tan σθ / H)²

with σθ = ``pitch_sigma_deg`` a documented pitch uncertainty; near frames, where the ground
model matters least, dominate the track. The Huber loss bounds what a bad frame (a cut-off
box, a merged box, a frame of another object after an id switch) can pull.

The weights shrink a distance-dependent ground error; they cannot remove an error that is
the same in every frame of a track (the road under the object offset from the modelled
plane: height and distance then read short by the same ratio), and where the ground is off
they lean towards frames that read near, which also read short. The weighted estimate is
the better one when the ground fits (KITTI tracking 0001, labelled boxes, fitted plane: cars
0.045 m vs the median's 0.054 m); ``estimator="median"`` is kept for cameras whose ground
is known to be rough.

Association, per frame (all steps vectorised over tracks × boxes):
1. predict each track's box one frame ahead with its smoothed velocity (constant velocity,
   which keeps ids apart when two objects cross);
2. pair predicted boxes with detections of the same class group by IoU ≥ ``iou_threshold``,
   best first;
3. pair what is left by centroid distance, at most ``centroid_gate`` times the predicted
   box's diagonal (small, fast objects whose boxes no longer overlap, and tracks that
   coasted through missed frames);
4. start a track for every unpaired detection; forget a track missed ``max_missed``
   frames in a row (1 s at 10 Hz).

The gate and the buffer were set on KITTI tracking 0001 (detector boxes, tiles, with the
plausibility check; ``mohe eval kitti-tracking``): gate 0.5 diagonals and 5 frames gave 7
identity switches over all labelled boxes (1 over clean ones), gate 1.0 gave 2 (0) and a
whole-track car error of 0.136 m instead of 0.150 m; 5, 10 or 30 frames of buffer made no
difference there (its gaps are at most 4 frames), 10 is the longer buffer for streams with
longer occlusions.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import numpy.typing as npt

from app.core.types import F64, I64
from app.detection.boxes import box_iou
from app.tracking.association import greedy_match
from app.tracking.defaults import (
    DEFAULT_HISTORY,
    DEFAULT_MAX_MISSED,
    DEFAULT_PITCH_SIGMA_DEG,
    TRACK_ESTIMATORS,
)
from app.tracking.robust import huber_location

# COCO vehicle classes one object flips between from frame to frame (a van is "car" in one
# frame and "truck" in the next); they share tracks. Other classes only pair with themselves.
DEFAULT_CLASS_GROUPS: Mapping[str, str] = {"truck": "car", "bus": "car"}
# A nominal vehicle mount (KITTI's 1.65 m); only its ratio to σθ·z matters next to the
# pixel noise, so a camera a few decimetres higher or lower weights nearly the same.
DEFAULT_CAMERA_HEIGHT_M = 1.65
# No frame is trusted to better than 1 cm: keeps weights finite when σ is 0 (sigma_px 0).
MIN_SIGMA_M = 0.01


class HeightTracker:
    """Tracks of one camera stream; feed its frames in order. Not thread-safe: one per stream.

    iou_threshold: least IoU between a predicted track box and a detection to pair them.
    centroid_gate: greatest centroid distance, in predicted-box diagonals, for the fallback.
    max_missed: frames a track survives without a detection (it coasts on its velocity).
    history: how many of a track's most recent measured heights it keeps (memory per track).
    estimator: "weighted" (σ-weighted Huber, the default) or "median" of the kept heights.
    pitch_sigma_deg: ground pitch uncertainty σθ in degrees for the weights.
    camera_height_m: camera height above the ground H in metres for the weights.
    class_groups: class name -> group name; classes of one group may share a track.
    """

    def __init__(
        self,
        *,
        iou_threshold: float = 0.3,
        centroid_gate: float = 1.0,
        max_missed: int = DEFAULT_MAX_MISSED,
        history: int = DEFAULT_HISTORY,
        estimator: str = "weighted",
        pitch_sigma_deg: float = DEFAULT_PITCH_SIGMA_DEG,
        camera_height_m: float = DEFAULT_CAMERA_HEIGHT_M,
        class_groups: Mapping[str, str] = DEFAULT_CLASS_GROUPS,
    ) -> None:
        if not 0.0 < iou_threshold <= 1.0:
            raise ValueError(f"iou_threshold must lie in (0, 1], got {iou_threshold}")
        if centroid_gate < 0.0:
            raise ValueError(f"centroid_gate must be ≥ 0, got {centroid_gate}")
        if max_missed < 0 or history < 1:
            raise ValueError(f"need max_missed ≥ 0 and history ≥ 1, got {max_missed}, {history}")
        if estimator not in TRACK_ESTIMATORS:
            raise ValueError(f"estimator must be one of {TRACK_ESTIMATORS}, got {estimator!r}")
        if not (np.isfinite(pitch_sigma_deg) and pitch_sigma_deg >= 0.0):
            raise ValueError(f"pitch_sigma_deg must be a finite number ≥ 0, got {pitch_sigma_deg}")
        if not (np.isfinite(camera_height_m) and camera_height_m > 0.0):
            raise ValueError(f"camera_height_m must be a finite number > 0, got {camera_height_m}")
        self.iou_threshold = iou_threshold
        self.centroid_gate = centroid_gate
        self.max_missed = max_missed
        self.history = history
        self.estimator = estimator
        self.pitch_sigma_deg = pitch_sigma_deg
        self.camera_height_m = camera_height_m
        self.class_groups = dict(class_groups)
        self._next_id = 1
        # Track state, T rows: box (T, 4) px, velocity (T, 4) px/frame, id (T,), group (T,),
        # frames missed in a row (T,), times paired (T,), and ring buffers of measured
        # heights (T, history) m and their standard deviations (T, history) m.
        self._box = np.zeros((0, 4), np.float64)
        self._velocity = np.zeros((0, 4), np.float64)
        self._id = np.zeros(0, np.int64)
        self._group = np.zeros(0, dtype=object)
        self._missed = np.zeros(0, np.int64)
        self._pairings = np.zeros(0, np.int64)
        self._heights = np.zeros((0, history), np.float64)
        self._sigma = np.zeros((0, history), np.float64)
        self._count = np.zeros(0, np.int64)

    def __len__(self) -> int:
        """Number of live tracks (including coasting ones)."""
        return int(self._id.size)

    def step(
        self,
        xyxy: npt.ArrayLike,
        class_names: list[str] | tuple[str, ...],
        height_m: npt.ArrayLike,
        valid: npt.ArrayLike,
        *,
        height_sigma_m: npt.ArrayLike | None = None,
        distance_m: npt.ArrayLike | None = None,
    ) -> tuple[I64, F64]:
        """Advance one frame.

        xyxy: (N, 4) boxes in px; class_names: N class names; height_m: (N,) per-frame
        heights in metres; valid: (N,) bool, which heights may enter their track;
        height_sigma_m: (N,) pixel-noise standard deviations in metres (None: 0);
        distance_m: (N,) foot distances in metres for the ground term (None: 0, i.e. no
        ground term). Returns (N,) int64 track ids and (N,) float64 track heights (NaN
        until the track has a valid height).
        """
        boxes = np.asarray(xyxy, dtype=np.float64).reshape(-1, 4)
        heights = np.asarray(height_m, dtype=np.float64).reshape(-1)
        ok = np.asarray(valid, dtype=np.bool_).reshape(-1) & np.isfinite(heights)
        n = boxes.shape[0]
        pixel_sigma = _per_box(height_sigma_m, n)
        distance = _per_box(distance_m, n)
        if len(class_names) != n or heights.shape != (n,) or ok.shape != (n,) or (
            pixel_sigma.shape != (n,) or distance.shape != (n,)
        ):
            raise ValueError(
                f"need one class name, height, valid flag, sigma and distance per box: {n} "
                f"boxes, {len(class_names)} names, {heights.shape[0]} heights, "
                f"{ok.shape[0]} flags, {pixel_sigma.shape[0]} sigmas, "
                f"{distance.shape[0]} distances"
            )
        sigma = self._frame_sigma(heights, pixel_sigma, distance)
        ok &= np.isfinite(sigma)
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
        self._push_heights(rows[ok[matched]], heights[matched & ok], sigma[matched & ok])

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
        self._push_heights(track_of_box[new & ok], heights[new & ok], sigma[new & ok])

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

    def _frame_sigma(self, heights: F64, pixel_sigma: F64, distance: F64) -> F64:
        """(N,) standard deviation in metres of each per-frame height (module docstring)."""
        slope = np.tan(np.radians(self.pitch_sigma_deg)) / self.camera_height_m
        ground = heights * distance * slope
        return np.asarray(np.maximum(np.hypot(pixel_sigma, ground), MIN_SIGMA_M), np.float64)

    def _push_heights(self, rows: I64, heights: F64, sigma: F64) -> None:
        """Append heights (K,) and their sigmas (K,) in metres to tracks ``rows`` (K,), unique."""
        slot = self._count[rows] % self.history
        self._heights[rows, slot] = heights
        self._sigma[rows, slot] = sigma
        self._count[rows] += 1

    def _track_heights(self, rows: I64) -> F64:
        """(K,) robust height of each track's kept heights, NaN for a track with none yet."""
        out = np.full(rows.shape[0], np.nan)
        has = self._count[rows] > 0
        if has.any():
            kept = self._heights[rows[has]]
            if self.estimator == "median":
                out[has] = np.nanmedian(kept, axis=1)
            else:
                out[has] = huber_location(kept, self._sigma[rows[has]])
        return out

    def _keep(self, keep: npt.NDArray[np.bool_]) -> None:
        self._box = self._box[keep]
        self._velocity = self._velocity[keep]
        self._id = self._id[keep]
        self._group = self._group[keep]
        self._missed = self._missed[keep]
        self._pairings = self._pairings[keep]
        self._heights = self._heights[keep]
        self._sigma = self._sigma[keep]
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
        self._heights = np.concatenate([self._heights, np.full((k, self.history), np.nan)])
        self._sigma = np.concatenate([self._sigma, np.full((k, self.history), np.nan)])
        self._count = np.concatenate([self._count, np.zeros(k, np.int64)])


def _per_box(values: npt.ArrayLike | None, n: int) -> F64:
    """(N,) float64 of an optional per-box array; zeros when None."""
    if values is None:
        return np.zeros(n, np.float64)
    return np.asarray(values, dtype=np.float64).reshape(-1)

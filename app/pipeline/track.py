"""Tracking a stream's frame results: `HeightTracker` (arrays in, ids out) fed from and
written back into a `FrameResult`."""

from __future__ import annotations

import dataclasses

import numpy as np

from app.pipeline.estimate import FrameResult
from app.tracking.tracker import HeightTracker


class FrameTracker(HeightTracker):
    """A `HeightTracker` that takes a stream's `FrameResult`s in order."""

    def update(self, result: FrameResult) -> FrameResult:
        """The next frame of this stream -> a copy with ``track_id`` and ``track_height_m``.

        Only heights of boxes whose foot lies in the ROI and that are finite enter a track;
        each is weighted by its pixel-noise σ (``height_sigma_pixel_m``: a calibration
        error is the same in every frame, no weighting removes it) and ``distance_m``.
        Objects the plausibility check flagged take no part at all (track id -1, no track
        height).
        """
        objects = result.objects
        valid = objects.in_roi & np.isfinite(objects.height_m)
        plausible = np.flatnonzero(result.plausible)
        labels = objects.labels
        track_id = np.full(len(objects), -1, np.int64)
        track_height = np.full(len(objects), np.nan)
        track_id[plausible], track_height[plausible] = self.step(
            objects.xyxy[plausible], [labels[i] for i in plausible.tolist()],
            objects.height_m[plausible], valid[plausible],
            height_sigma_m=objects.height_sigma_pixel_m[plausible],
            distance_m=objects.distance_m[plausible],
        )
        tracked = objects.with_columns(track_id=track_id, track_height_m=track_height)
        return dataclasses.replace(result, objects=tracked)

"""The per-track height's choices and defaults, free of numpy so the CLI can show them."""

from __future__ import annotations

TRACK_ESTIMATORS: tuple[str, ...] = ("weighted", "median")
# Ground pitch uncertainty of a calibrated camera, degrees: the KITTI development planes
# differ from their mean by up to about 0.5°, and the road's own grade changes by as much
# along a drive; 0.75° sits between.
DEFAULT_PITCH_SIGMA_DEG = 0.75
# Frames a track survives without a detection before it ends (1 s at 10 Hz); the track
# lifecycle (events, history, the tracks CSV) ends a track on the same frame.
DEFAULT_MAX_MISSED = 10
# Most recent heights a track keeps: 30 s at 10 Hz, a few kB per track.
DEFAULT_HISTORY = 300

"""Calibrating a running camera: collect walk observations from the frames it measures.

A session (one per camera) is fed every `FrameResult` the service produces for its camera
(``/estimate`` and ``/stream``). It keeps the boxes `auto` would keep — confident, whole,
upright people (`app.calibration.auto.select_boxes`) — in the profile's pixels (a frame of
another size is mapped back), at most one per track per ``min_move`` of foot motion (frames
without track ids: none within ``min_move`` of an earlier foot), and fits the walk model
(`fit_walk`, the profile's intrinsics) on demand. ``commit`` writes the fitted mount and its
covariance into the profile file, atomically, keeping the old file as ``<name>.bak``.

Thread-safe: observations arrive from the service's workers while the API reads progress.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from app.calibration.auto import AutoOptions, select_boxes
from app.calibration.chessboard import CalibrationError
from app.calibration.walk import PRIORS, HeightPrior, WalkFit, fit_walk, verdict
from app.core.errors import MoheError

if TYPE_CHECKING:
    from app.geometry.profile import CameraProfile
    from app.pipeline.estimate import FrameResult
    from app.pipeline.service import CameraEntry, Measured

F64 = npt.NDArray[np.float64]
MAX_OBSERVATIONS = 5000
# Coverage is counted in a grid of this many cells a side over the image.
_COVERAGE_CELLS = 4


class CalibrationConflict(MoheError):
    """The calibration request does not fit the session's state (409)."""

    status = 409
    code = "calibration_conflict"


class NoCalibration(MoheError):
    """No calibration session for that camera (404)."""

    status = 404
    code = "no_calibration"


@dataclass(frozen=True)
class Committed:
    """What commit wrote: the profile, the backup (None for a new file) and the fit."""

    profile: CameraProfile
    path: Path
    backup: Path | None
    fit: WalkFit


class CalibrationSession:
    """Observations of one camera and the walk fit over them (module docstring)."""

    def __init__(
        self,
        camera: str,
        profile: CameraProfile,
        *,
        height_m: float | None = None,
        options: AutoOptions | None = None,
    ) -> None:
        if height_m is not None and not (math.isfinite(height_m) and 0.3 < height_m < 3.0):
            raise ValueError(f"height_m must lie in (0.3, 3.0) metres, got {height_m}")
        self.camera = camera
        self.profile = profile
        self.height_m = height_m
        self.options = options or AutoOptions()
        self.started = time.time()
        self.frames = 0
        self._lock = threading.Lock()
        self._head: list[tuple[float, float]] = []
        self._foot: list[tuple[float, float]] = []
        self._track: list[str] = []
        self._label: list[str] = []
        self._last_foot: dict[str, tuple[float, float]] = {}
        self._per_track: dict[str, int] = {}
        self._fit: tuple[int, WalkFit | CalibrationError] | None = None

    @property
    def observations(self) -> int:
        """Observations kept so far."""
        with self._lock:
            return len(self._track)

    def observe(self, result: FrameResult) -> int:
        """Keep the qualifying boxes of one frame; returns how many were kept."""
        w0, h0 = self.profile.image_size
        sx, sy = w0 / result.width, h0 / result.height
        det = result.detections
        good = select_boxes(det, (result.width, result.height), self.options)
        min_move = self.options.min_move * math.hypot(w0, h0)
        kept = 0
        with self._lock:
            self.frames += 1
            for j in np.flatnonzero(good).tolist():
                if len(self._foot) >= MAX_OBSERVATIONS:
                    break
                x1, y1, x2, y2 = (float(v) for v in det.xyxy[j])
                # Back to the profile's pixels (pixel centres kept, as cv2.resize does).
                u = (0.5 * (x1 + x2) + 0.5) * sx - 0.5
                foot = (u, (y2 + 0.5) * sy - 0.5)
                head = (u, (y1 + 0.5) * sy - 0.5)
                label = det.labels[j]
                if result.track_id is not None:
                    key = f"{label}:{int(result.track_id[j])}"
                    last = self._last_foot.get(key)
                    if last is not None and math.dist(last, foot) < min_move:
                        continue
                    if self._per_track.get(key, 0) >= self.options.max_per_track:
                        continue
                else:
                    key = f"{label}@{self.frames}:{j}"
                    if self._foot and np.min(np.hypot(*(np.array(self._foot) - foot).T)) < (
                            min_move):
                        continue
                self._last_foot[key] = foot
                self._per_track[key] = self._per_track.get(key, 0) + 1
                self._head.append(head)
                self._foot.append(foot)
                self._track.append(key)
                self._label.append(label)
                kept += 1
        return kept

    def _snapshot(self) -> tuple[F64, F64, list[str], list[str]]:
        with self._lock:
            return (np.array(self._head, dtype=np.float64).reshape(-1, 2),
                    np.array(self._foot, dtype=np.float64).reshape(-1, 2),
                    list(self._track), list(self._label))

    def fit(self) -> WalkFit:
        """The walk fit over the observations so far (cached until new ones arrive).

        Raises CalibrationError with what is missing when no fit can be made yet.
        """
        from app.geometry.camera import undistort_points

        head, foot, track, label = self._snapshot()
        if self._fit is not None and self._fit[0] == len(track):
            cached = self._fit[1]
            if isinstance(cached, CalibrationError):
                raise cached
            return cached
        profile = self.profile
        K = profile.intrinsics.matrix()
        coefficients = np.array(profile.distortion.coefficients, dtype=np.float64)
        head_u = undistort_points(head, K, profile.distortion.model, coefficients)
        foot_u = undistort_points(foot, K, profile.distortion.model, coefficients)
        counts: dict[str, int] = {}
        for t in track:
            counts[t] = counts.get(t, 0) + 1
        priors: list[HeightPrior] = [PRIORS.get(name, PRIORS["person"]) for name in label]
        try:
            if len(track) == 0:
                raise CalibrationError("no observations yet: have a person walk through the "
                                       "view while frames are sent to this camera")
            fit = fit_walk(
                head_u, foot_u, profile.image_size, height_m=self.height_m, track=track,
                prior=priors, focal_px=float(K[0, 0]), principal_px=(float(K[0, 2]),
                                                                     float(K[1, 2])),
                sigma_px=1.5, weight=np.array([counts[t] ** -0.25 for t in track]),
            )
        except CalibrationError as exc:
            self._fit = (len(track), exc)
            raise
        self._fit = (len(track), fit)
        return fit

    def progress(self) -> dict[str, Any]:
        """What a client polls: counts, how much of the image the feet cover, the fit."""
        _, foot, track, _ = self._snapshot()
        w, h = self.profile.image_size
        coverage_rows = 0.0
        cells = 0
        if len(foot):
            lo, hi = np.percentile(foot[:, 1], [10, 90])
            coverage_rows = float(max(hi - lo, 0.0) / h)
            cx = np.clip((foot[:, 0] / w * _COVERAGE_CELLS).astype(int), 0, _COVERAGE_CELLS - 1)
            cy = np.clip((foot[:, 1] / h * _COVERAGE_CELLS).astype(int), 0, _COVERAGE_CELLS - 1)
            cells = len(set(zip(cx.tolist(), cy.tolist(), strict=True)))
        body: dict[str, Any] = {
            "camera": self.camera,
            "height_m": self.height_m,
            "classes": list(self.options.classes),
            "started": round(self.started, 3),
            "frames": self.frames,
            "observations": len(track),
            "tracks": len(set(track)),
            "coverage": {"rows": round(coverage_rows, 3),
                         "cells": cells, "of_cells": _COVERAGE_CELLS**2},
            "fit": None,
            "fit_error": None,
        }
        try:
            fit = self.fit()
        except CalibrationError as exc:
            body["fit_error"] = str(exc)
            return body
        from app.geometry.camera import undistort_points

        K = self.profile.intrinsics.matrix()
        coefficients = np.array(self.profile.distortion.coefficients, dtype=np.float64)
        word, sentence = verdict(fit, self.profile.image_size, undistort_points(
            foot, K, self.profile.distortion.model, coefficients))
        body["fit"] = {
            "height_m": round(fit.height_m, 4), "pitch_deg": round(fit.pitch_deg, 3),
            "roll_deg": round(fit.roll_deg, 3),
            "sigma": {k: round(v, 5) for k, v in fit.sigma.items()},
            "rms_px": round(fit.rms_px, 3), "inliers": int(fit.inlier.sum()),
            "verdict": word, "summary": sentence,
        }
        return body

    def commit(self, path: Path) -> Committed:
        """Write the fitted mount and covariance into the profile at ``path`` (atomic, with
        a backup). Raises CalibrationConflict (409) when no fit can be made yet."""
        from app.calibration.store import save_profile
        from app.geometry.profile import CameraProfile

        try:
            fit = self.fit()
        except CalibrationError as exc:
            raise CalibrationConflict(f"no calibration can be fitted yet: {exc}") from exc
        data = self.profile.model_dump(mode="json", exclude_none=True)
        data["ground"] = {"mount": {"height_m": round(fit.height_m, 6),
                                    "pitch_deg": round(fit.pitch_deg, 6),
                                    "roll_deg": round(fit.roll_deg, 6)}}
        data["calibration"] = {
            "method": "auto", "parameters": list(fit.parameters),
            "covariance": fit.covariance.tolist(), "rms_px": round(fit.rms_px, 4),
            "observations": len(fit.inlier), "inliers": int(fit.inlier.sum()),
        }
        profile = CameraProfile.model_validate(data)
        profile.geometry()
        backup = save_profile(profile, path, backup=True)
        return Committed(profile=profile, path=path, backup=backup, fit=fit)


class CalibrationSessions:
    """The running sessions, one per camera id (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._sessions: dict[str, CalibrationSession] = {}

    def start(self, session: CalibrationSession) -> CalibrationSession:
        """Register a new session; CalibrationConflict when the camera already has one."""
        with self._lock:
            running = self._sessions.get(session.camera)
            if running is not None:
                raise CalibrationConflict(
                    f"camera {session.camera!r} is already collecting a calibration "
                    f"({running.observations} observations); commit or DELETE it first")
            self._sessions[session.camera] = session
        return session

    def get(self, camera: str) -> CalibrationSession:
        """The camera's session; NoCalibration (404) when none runs."""
        with self._lock:
            session = self._sessions.get(camera)
        if session is None:
            raise NoCalibration(f"no calibration is running for camera {camera!r}; POST "
                                f"/cameras/{camera}/calibration to start one")
        return session

    def stop(self, camera: str) -> CalibrationSession:
        """End and return the camera's session; NoCalibration when none runs."""
        with self._lock:
            session = self._sessions.pop(camera, None)
        if session is None:
            raise NoCalibration(f"no calibration is running for camera {camera!r}")
        return session

    def on_result(self, entry: CameraEntry, measured: Measured) -> None:
        """The service's result listener: feed a measured frame to its camera's session."""
        with self._lock:
            session = self._sessions.get(entry.id)
        if session is not None:
            session.observe(measured.result)

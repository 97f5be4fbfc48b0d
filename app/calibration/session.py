"""Calibrating a running camera: collect walk observations from the frames it measures.

A session (one per camera) is fed every `FrameResult` the service produces for its camera
(``/estimate``, ``/stream`` and its pulled source). Its boxes go through the same
`ObservationCollector` and the same fit (`fit_collected`, with the lens plan of
`app.calibration.plan`: the focal length fitted when the profile's was itself fitted or
when asked, k1 when no distortion is given, straight edges of a frame constraining it) as
``mohe calibrate auto``, so the same frames give the same answer in both.

A session belongs to the camera as it was when it started: its image size, intrinsics and
distortion (what the observations' pixels mean) and its ground and calibration (what the
fit replaces). When the camera's current profile differs in any of them — it was replaced,
or deleted and added again — the session has ended: it takes no more frames, and its
progress and commit answer 409 with what changed. ``commit`` merges the fitted mount and
its covariance into the camera's *current* profile file (every other field — ROI,
description, source, detector — as it is now), atomically, keeping the old file as
``<name>.bak``.

Thread-safe: observations arrive from the service's workers while the API reads progress.
"""

from __future__ import annotations

import json
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from app.calibration.auto import AutoOptions, Collected, ObservationCollector, fit_collected
from app.calibration.errors import CalibrationError
from app.calibration.plan import fitted_change, frame_lines, profile_lens_plan
from app.calibration.verdict import judge_walk, verdict_sentence
from app.calibration.walk import WalkFit, fitted_hfov_deg
from app.camera.edit import ProfileChangeError, apply_change
from app.camera.store import DEFAULT_HISTORY, load_profile
from app.core.errors import MoheError
from app.core.types import F64

if TYPE_CHECKING:
    from app.camera.profile import CameraProfile
    from app.pipeline.camera_registry import CameraEntry
    from app.pipeline.estimate import FrameResult
    from app.pipeline.frame_service import Measured

# Coverage is counted in a grid of this many cells a side over the image.
_COVERAGE_CELLS = 4
#: The profile fields a session depends on: the pixels' meaning, and what the fit sets.
BASIS_FIELDS = ("image_size", "intrinsics", "distortion", "ground", "calibration")


class CalibrationConflict(MoheError):
    """The calibration request does not fit the session's state (409)."""

    status = 409
    code = "calibration_conflict"


class CalibrationEnded(CalibrationConflict):
    """The session's camera changed since it started, which ended it (409)."""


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


def basis(profile: CameraProfile) -> dict[str, Any]:
    """The fields of ``profile`` a session depends on (``BASIS_FIELDS``), as JSON data."""
    data = profile.model_dump(mode="json", include=set(BASIS_FIELDS))
    return {k: data.get(k) for k in BASIS_FIELDS}


def changed_fields(before: dict[str, Any], profile: CameraProfile | None) -> list[str]:
    """The basis fields that differ between ``before`` and ``profile`` (all: no profile)."""
    if profile is None:
        return list(BASIS_FIELDS)
    now = basis(profile)
    return [k for k in BASIS_FIELDS if now[k] != before[k]]


class CalibrationSession:
    """Observations of one camera and the walk fit over them (module docstring)."""

    def __init__(
        self,
        camera: str,
        profile: CameraProfile,
        *,
        height_m: float | None = None,
        options: AutoOptions | None = None,
        fit_focal: bool = False,
    ) -> None:
        if height_m is not None and not (math.isfinite(height_m) and 0.3 < height_m < 3.0):
            raise ValueError(f"height_m must lie in (0.3, 3.0) metres, got {height_m}")
        self.camera = camera
        self.profile = profile
        self.basis = basis(profile)
        self.height_m = height_m
        self.options = options or AutoOptions()
        # The lens the fit takes and what it fits, by the CLI's rule (app.calibration.plan).
        self.plan = profile_lens_plan(profile, fit_focal=fit_focal)
        self._lines: tuple[int, list[F64]] | None = None
        self.started = time.time()
        self._lock = threading.Lock()
        w, h = profile.image_size
        self._collector = ObservationCollector(self.options, (int(w), int(h)))
        self._fit: tuple[int, WalkFit | CalibrationError] | None = None
        self._matched: CameraProfile | None = profile

    @property
    def frames(self) -> int:
        """Frames seen so far."""
        with self._lock:
            return self._collector.frames

    @property
    def observations(self) -> int:
        """Observations kept so far."""
        return len(self._collected().track)

    def conflict(self, current: CameraProfile | None) -> CalibrationEnded | None:
        """Why this session no longer fits the camera's ``current`` profile (None: it does)."""
        if current is not None and current is self._matched:
            return None
        changed = changed_fields(self.basis, current)
        if not changed:
            self._matched = current
            return None
        what = ("the camera was removed or failed to load" if current is None
                else f"the camera's {', '.join(changed)} changed")
        return CalibrationEnded(
            f"the calibration of camera {self.camera!r} has ended: {what} since it started; "
            f"POST /cameras/{self.camera}/calibration to start a new one")

    def observe(self, result: FrameResult) -> int:
        """Keep the qualifying boxes of one frame; returns how many were kept."""
        with self._lock:
            return self._collector.add(result.detector_detections, (result.width, result.height),
                                       image=result.image_bgr)

    def _collected(self) -> Collected:
        with self._lock:
            return self._collector.collected()

    def fit(self) -> WalkFit:
        """The walk fit over the observations so far (cached until new ones arrive).

        Raises CalibrationError with what is missing when no fit can be made yet.
        """
        with self._lock:
            found = self._collector.collected()
            key = self._collector.candidates
        if self._fit is not None and self._fit[0] == key:
            cached = self._fit[1]
            if isinstance(cached, CalibrationError):
                raise cached
            return cached
        w, h = self.profile.image_size
        lines = self._frame_lines(found, (int(w), int(h)))
        try:
            if found.frames == 0 or found.boxes == 0:
                raise CalibrationError(
                    f"no observations yet ({found.frames} frames, {found.boxes} "
                    f"{'/'.join(self.options.classes)} boxes): have a person walk through "
                    "the view while frames are sent to this camera")
            fit = fit_collected(found, self.options, image_size=(int(w), int(h)),
                                K=self.plan.K, distortion=self.plan.distortion,
                                fit_k1=self.plan.fit_k1, lines=lines, height_m=self.height_m,
                                sigma_px=1.5, style="api")
        except CalibrationError as exc:
            self._fit = (key, exc)
            raise
        self._fit = (key, fit)
        return fit

    def _frame_lines(self, found: Collected, size: tuple[int, int]) -> list[F64]:
        """The straight edges of the collector's example frame (kept while it is the same)."""
        example = found.example
        key = id(example)
        if self._lines is None or self._lines[0] != key:
            self._lines = (key, frame_lines(example, size))
        return self._lines[1]

    def progress(self) -> dict[str, Any]:
        """What a client polls: counts, how much of the image the feet cover, the fit."""
        found = self._collected()
        foot, track = found.foot_px, found.track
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
            "frames": found.frames,
            "boxes": found.boxes,
            "observations": len(track),
            "tracks": len(set(track)),
            "dropped": {k: v for k, v in found.dropped.items() if v},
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
        judged = judge_walk(fit, self.profile.image_size)
        lens = fitted_lens(fit, self.profile.image_size)
        body["fit"] = {
            "height_m": round(fit.height_m, 4), "pitch_deg": round(fit.pitch_deg, 3),
            "roll_deg": round(fit.roll_deg, 3),
            "sigma": {k: round(v, 5) for k, v in fit.sigma.items()},
            "rms_px": round(fit.rms_px, 3), "inliers": int(fit.inlier.sum()),
            "focal_px": round(fit.focal_px, 2), "focal_fitted": fit.focal_fitted,
            "k1": None if fit.k1 is None else round(fit.k1, 5),
            "lens": lens,
            "verdict": judged.grade, "summary": verdict_sentence(judged),
        }
        return body

    def commit(self, path: Path, keep: int = DEFAULT_HISTORY) -> Committed:
        """Merge the fit into the profile file at ``path`` as it is now: the mount, its
        calibration block and, when fitted, the focal length and lens k1 (``fitted_change``,
        as ``mohe calibrate`` writes them), atomically, with a backup. Raises
        CalibrationConflict (409) when no fit can be made yet, or when the file's image
        size, intrinsics, distortion, ground or calibration are no longer those the session
        started with. ``keep``: earlier versions of the file kept."""

        try:
            current = load_profile(path)
        except (OSError, ValueError) as exc:
            raise CalibrationEnded(
                f"the profile of camera {self.camera!r} cannot be read now ({type(exc).__name__}"
                "); the calibration was not written") from exc
        stale = self.conflict(current)
        if stale is not None:
            raise stale
        try:
            fit = self.fit()
        except CalibrationError as exc:
            raise CalibrationConflict(f"no calibration can be fitted yet: {exc}") from exc
        data = json.loads(path.read_text(encoding="utf-8"))
        data.setdefault("id", path.stem)
        w, h = self.profile.image_size
        fitted = fitted_change(fit, (int(w), int(h)), "auto")
        try:
            edited = apply_change(data, fitted, path=path, keep=keep)
        except ProfileChangeError as exc:
            raise CalibrationConflict(f"the fit makes no valid profile: {exc}") from exc
        profile, backup = edited.profile, edited.backup
        return Committed(profile=profile, path=path, backup=backup, fit=fit)


def fitted_lens(fit: WalkFit, image_size: tuple[int, int]) -> dict[str, Any]:
    """The lens a walk fit describes, for a client: focal length (px, fitted or given) and
    its horizontal field of view (degrees), each with its 1-σ when fitted (else None),
    whether the field-of-view prior set f, and the radial k1 (OpenCV's) ± σ when fitted."""
    f = fit.focal_px
    sigma = fit.sigma
    f_sigma = sigma.get("focal_px") if fit.focal_fitted else None
    half = 0.5 * image_size[0]
    hfov = fitted_hfov_deg(fit, image_size)
    # d(hfov)/df = −w / (f² + w²/4) radians per pixel.
    hfov_sigma = (None if f_sigma is None
                  else math.degrees(2.0 * half / (f * f + half * half)) * f_sigma)
    return {
        "focal_px": round(f, 2), "focal_fitted": fit.focal_fitted,
        "focal_sigma_px": None if f_sigma is None else round(f_sigma, 2),
        "focal_from_prior": bool(fit.focal_fitted and fit.focal_from_prior),
        "hfov_deg": round(hfov, 3),
        "hfov_sigma_deg": None if hfov_sigma is None else round(hfov_sigma, 3),
        "k1": None if fit.k1 is None else round(fit.k1, 5),
        "k1_sigma": None if fit.k1_sigma is None else round(fit.k1_sigma, 5),
    }


class CalibrationSessions:
    """The running sessions, one per camera id (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._sessions: dict[str, CalibrationSession] = {}

    def start(self, session: CalibrationSession) -> CalibrationSession:
        """Register a new session; CalibrationConflict when the camera already has one
        (an ended one, of the camera as it was before a change, is replaced)."""
        with self._lock:
            running = self._sessions.get(session.camera)
            if running is not None and running.basis == session.basis:
                raise CalibrationConflict(
                    f"camera {session.camera!r} is already collecting a calibration "
                    f"({running.observations} observations); commit or DELETE it first")
            self._sessions[session.camera] = session
        return session

    def get(self, camera: str, current: CameraProfile | None = None) -> CalibrationSession:
        """The camera's session; NoCalibration (404) when none runs. With the camera's
        ``current`` profile: CalibrationConflict (409) when the session has ended because
        the camera changed (it is then dropped)."""
        with self._lock:
            session = self._sessions.get(camera)
        if session is None:
            raise NoCalibration(f"no calibration is running for camera {camera!r}; POST "
                                f"/cameras/{camera}/calibration to start one")
        if current is not None:
            stale = session.conflict(current)
            if stale is not None:
                self.end(camera, session)
                raise stale
        return session

    def stop(self, camera: str) -> CalibrationSession:
        """End and return the camera's session; NoCalibration when none runs."""
        with self._lock:
            session = self._sessions.pop(camera, None)
        if session is None:
            raise NoCalibration(f"no calibration is running for camera {camera!r}")
        return session

    def end(self, camera: str, session: CalibrationSession | None = None) -> bool:
        """Drop the camera's session (only ``session``, when given); whether one was."""
        with self._lock:
            running = self._sessions.get(camera)
            if running is None or (session is not None and running is not session):
                return False
            del self._sessions[camera]
            return True

    def on_result(self, entry: CameraEntry, measured: Measured) -> None:
        """The service's result listener: feed a measured frame to its camera's session
        (a session of the camera as it was before a change takes no more frames)."""
        with self._lock:
            session = self._sessions.get(entry.id)
        if session is not None and session.conflict(entry.profile) is None:
            session.observe(measured.result)

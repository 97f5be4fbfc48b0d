"""/cameras/{id}/calibration: calibrate a running camera from the frames it receives.

    POST   /cameras/{id}/calibration          start collecting (optional height_m)
    GET    /cameras/{id}/calibration          progress: observations, coverage, current fit
    POST   /cameras/{id}/calibration/commit   merge the fit into the camera's current profile
    DELETE /cameras/{id}/calibration          cancel

A session ends when its camera is removed, or replaced with another image size, intrinsics,
distortion, ground or calibration: its progress and commit then answer 409 with what
changed, once, and 404 after that.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Iterator
from pathlib import Path as Path_
from typing import Annotated, Any

from fastapi import APIRouter, Body, Depends, Path, Request
from pydantic import BaseModel, ConfigDict, Field

from app.api.changes import change
from app.api.deps import Authorized, Service, error_docs
from app.api.runtime import runtime_of
from app.calibration.auto import AutoOptions
from app.calibration.session import (
    CalibrationEnded,
    CalibrationSession,
    CalibrationSessions,
    fitted_lens,
)
from app.calibration.walk import PRIORS
from app.core.errors import InvalidOption, UnknownCamera
from app.pipeline.camera_registry import CameraEntry
from app.pipeline.service import MeasureService

router = APIRouter(dependencies=[Authorized])


async def get_sessions(request: Request) -> CalibrationSessions:
    """The app's running calibrations (set by the lifespan)."""
    sessions: CalibrationSessions = request.app.state.calibrations
    return sessions


Sessions = Annotated[CalibrationSessions, Depends(get_sessions)]
CameraId = Annotated[str, Path(max_length=128, description="camera id")]
_ERRORS = error_docs({
    401: "missing or wrong API key (only when MOHE_API_KEY is set)",
    404: "unknown camera, or no calibration running for it",
    409: "a calibration is already running (POST); no fit can be made yet (commit); the "
         "camera changed since the calibration started (it has ended)",
    422: "bad option",
    503: "not ready or camera in error",
})


class StartCalibration(BaseModel):
    """height_m: the reference walker's height (else each class's prior); classes: which
    detections to use (person, car); min_confidence: least box confidence; min_aspect:
    least height/width of a person box (upright people only; default: 80 % of each walker's
    own median height/width, at least 1); fit_focal: fit the focal length even when the
    profile's was measured (it is fitted anyway when an earlier walk fitted it; lens k1 is
    fitted when the profile gives no distortion), as ``mohe calibrate --fit-focal``."""

    model_config = ConfigDict(extra="forbid")

    height_m: Annotated[float, Field(gt=0.3, lt=3.0)] | None = None
    classes: Annotated[list[str], Field(min_length=1, max_length=len(PRIORS))] = ["person"]
    min_confidence: Annotated[float, Field(ge=0, le=1)] = 0.5
    min_aspect: Annotated[float, Field(gt=0, le=10)] | None = None
    fit_focal: bool = False


@contextlib.contextmanager
def _ending_with_camera(sessions: CalibrationSessions, camera_id: str) -> Iterator[None]:
    """A camera that is gone ends its session (the 404 passes on)."""
    try:
        yield
    except UnknownCamera:
        sessions.end(camera_id)
        raise


def _camera(service: MeasureService, sessions: CalibrationSessions,
            camera_id: str) -> CameraEntry:
    with _ending_with_camera(sessions, camera_id):
        entry = service.lookup(camera_id)
    if entry.profile is None:
        sessions.end(entry.id)
    return service.camera(camera_id)


@router.post("/cameras/{camera_id}/calibration", status_code=201, responses=_ERRORS,
             summary="Start calibrating a camera from the frames it receives")
async def start(
    service: Service, sessions: Sessions, camera_id: CameraId,
    body: Annotated[StartCalibration | None, Body()] = None,
) -> dict[str, Any]:
    entry = service.camera(camera_id)
    assert entry.profile is not None
    options = body or StartCalibration()
    unknown = [c for c in options.classes if c not in PRIORS]
    if unknown:
        raise InvalidOption(f"classes: a height prior is known for {', '.join(PRIORS)}; "
                            f"got {unknown}")
    session = CalibrationSession(
        entry.id, entry.profile, height_m=options.height_m, fit_focal=options.fit_focal,
        options=AutoOptions(classes=tuple(options.classes),
                            min_confidence=options.min_confidence,
                            min_person_aspect=options.min_aspect),
    )
    sessions.start(session)
    return session.progress()


@router.get("/cameras/{camera_id}/calibration", responses=_ERRORS,
            summary="Progress of a camera's calibration and its current fit")
async def progress(service: Service, sessions: Sessions, camera_id: CameraId) -> dict[str, Any]:
    entry = _camera(service, sessions, camera_id)
    session = sessions.get(entry.id, entry.profile)
    return await asyncio.to_thread(session.progress)


@router.post("/cameras/{camera_id}/calibration/commit", responses=_ERRORS,
             summary="Apply the fit: write the profile (the old one kept as .bak)")
async def commit(
    request: Request, service: Service, sessions: Sessions, camera_id: CameraId
) -> dict[str, Any]:
    entry = _camera(service, sessions, camera_id)
    session = sessions.get(entry.id, entry.profile)
    path = entry.path
    assert path is not None  # registered cameras come from profile files
    # Merged into the current file, written and reloaded as every change of the folder is,
    # one at a time: the camera measures with the new fit at once, its source follows.
    try:
        keep = service.settings.profile_history
        done = (await change(runtime_of(request), service,
                             lambda: session.commit(path, keep=keep))).result
    except CalibrationEnded:
        sessions.end(entry.id, session)
        raise
    sessions.end(entry.id, session)
    fit = done.fit
    folder = service.settings.calibrations
    return {
        "camera": entry.id, "profile": _relative(done.path, folder),
        "backup": None if done.backup is None else _relative(done.backup, folder),
        "mount": {"height_m": round(fit.height_m, 4), "pitch_deg": round(fit.pitch_deg, 3),
                  "roll_deg": round(fit.roll_deg, 3)},
        "sigma": {k: round(v, 5) for k, v in fit.sigma.items()},
        "lens": fitted_lens(fit, done.profile.image_size),
        "observations": len(fit.inlier), "inliers": int(fit.inlier.sum()),
    }


@router.delete("/cameras/{camera_id}/calibration", responses=_ERRORS,
               summary="Cancel a camera's calibration")
async def cancel(service: Service, sessions: Sessions, camera_id: CameraId) -> dict[str, Any]:
    with _ending_with_camera(sessions, camera_id):
        entry = service.lookup(camera_id)
    session = sessions.stop(entry.id)
    return {"camera": session.camera, "cancelled": True,
            "observations": session.observations}


def _relative(path: Path_, folder: Path_) -> str | None:
    """``path`` relative to the calibrations folder (no absolute path leaves the service);
    None for a file outside it."""
    try:
        return path.resolve().relative_to(folder.resolve()).as_posix()
    except ValueError:
        return None

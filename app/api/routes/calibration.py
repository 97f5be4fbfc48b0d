"""/cameras/{id}/calibration: calibrate a running camera from the frames it receives.

    POST   /cameras/{id}/calibration          start collecting (optional height_m)
    GET    /cameras/{id}/calibration          progress: observations, coverage, current fit
    POST   /cameras/{id}/calibration/commit   write the fit into the profile (409: no fit yet)
    DELETE /cameras/{id}/calibration          cancel
"""

from __future__ import annotations

import asyncio
from typing import Annotated, Any

from fastapi import APIRouter, Body, Depends, Path, Request
from pydantic import BaseModel, ConfigDict, Field

from app.api.deps import Authorized, Service, error_docs
from app.api.live import change, live_of
from app.calibration.auto import AutoOptions
from app.calibration.session import CalibrationSession, CalibrationSessions
from app.calibration.walk import PRIORS
from app.core.errors import InvalidOption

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
    409: "a calibration is already running (POST), or no fit can be made yet (commit)",
    422: "bad option",
    503: "not ready or camera in error",
})


class StartCalibration(BaseModel):
    """height_m: the reference walker's height (else each class's prior); classes: which
    detections to use (person, car); min_confidence: least box confidence; min_aspect:
    least height/width of a person box (upright people only)."""

    model_config = ConfigDict(extra="forbid")

    height_m: Annotated[float, Field(gt=0.3, lt=3.0)] | None = None
    classes: Annotated[list[str], Field(min_length=1, max_length=len(PRIORS))] = ["person"]
    min_confidence: Annotated[float, Field(ge=0, le=1)] = 0.5
    min_aspect: Annotated[float, Field(gt=0, le=10)] = AutoOptions.min_person_aspect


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
        entry.id, entry.profile, height_m=options.height_m,
        options=AutoOptions(classes=tuple(options.classes),
                            min_confidence=options.min_confidence,
                            min_person_aspect=options.min_aspect),
    )
    sessions.start(session)
    return session.progress()


@router.get("/cameras/{camera_id}/calibration", responses=_ERRORS,
            summary="Progress of a camera's calibration and its current fit")
async def progress(service: Service, sessions: Sessions, camera_id: CameraId) -> dict[str, Any]:
    session = sessions.get(service.camera(camera_id).id)
    return await asyncio.to_thread(session.progress)


@router.post("/cameras/{camera_id}/calibration/commit", responses=_ERRORS,
             summary="Apply the fit: write the profile (the old one kept as .bak)")
async def commit(
    request: Request, service: Service, sessions: Sessions, camera_id: CameraId
) -> dict[str, Any]:
    entry = service.camera(camera_id)
    session = sessions.get(entry.id)
    path = entry.path
    assert path is not None  # registered cameras come from profile files
    # Written and reloaded as every change of the folder is, one at a time: the camera
    # measures with the new fit at once.
    done = (await change(live_of(request), service, lambda: session.commit(path))).result
    sessions.stop(entry.id)
    fit = done.fit
    return {
        "camera": entry.id, "profile": str(done.path),
        "backup": None if done.backup is None else str(done.backup),
        "mount": {"height_m": round(fit.height_m, 4), "pitch_deg": round(fit.pitch_deg, 3),
                  "roll_deg": round(fit.roll_deg, 3)},
        "sigma": {k: round(v, 5) for k, v in fit.sigma.items()},
        "observations": len(fit.inlier), "inliers": int(fit.inlier.sum()),
    }


@router.delete("/cameras/{camera_id}/calibration", responses=_ERRORS,
               summary="Cancel a camera's calibration")
async def cancel(service: Service, sessions: Sessions, camera_id: CameraId) -> dict[str, Any]:
    session = sessions.stop(service.camera(camera_id).id)
    return {"camera": session.camera, "cancelled": True,
            "observations": session.observations}

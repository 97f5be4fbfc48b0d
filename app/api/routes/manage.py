"""Camera management without a restart: PUT/DELETE /cameras/{id}, POST /cameras/reload.

The calibrations folder stays the one source of truth: PUT validates a profile and writes
it there atomically (the previous file kept as ``<id>.json.bak``), DELETE removes the file
(kept as ``.bak`` too), and both then reload the folder, which is also what
``POST /cameras/reload`` and SIGHUP do. A profile that does not validate is refused with 422
naming the field, before anything is written, so the running camera keeps its profile.
"""

from __future__ import annotations

import asyncio
import shutil
from typing import Annotated, Any

import orjson
from fastapi import APIRouter, Path, Request
from fastapi.responses import Response
from pydantic import BaseModel, ValidationError

from app.api.body import read_limited
from app.api.deps import Authorized, Service
from app.api.live import live_of, reload
from app.api.routes.cameras import summarise
from app.api.routes.estimate import ERRORS
from app.calibration.store import save_profile
from app.core.errors import MoheError, validation_detail
from app.geometry.profile import CameraProfile
from app.pipeline.service import detector_spec
from app.schemas import CameraSummary

router = APIRouter(prefix="/cameras", tags=["cameras"], dependencies=[Authorized])

#: A camera id is a file stem in the calibrations folder: no path separators, no dot first.
CAMERA_ID = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
_MAX_PROFILE_BYTES = 1024 * 1024
CameraId = Annotated[str, Path(pattern=CAMERA_ID, description="camera id (file stem)")]


class InvalidProfile(MoheError):
    """A profile that does not validate (422); the detail names the field."""

    status = 422
    code = "invalid_profile"


class ReloadReport(BaseModel):
    cameras: list[str]
    errors: dict[str, str]
    added: list[str]
    changed: list[str]
    removed: list[str]


def parse_profile(body: bytes, camera_id: str) -> CameraProfile:
    """Validate a profile JSON object for ``camera_id`` (its ``id``, if given, must match);
    InvalidProfile names the field and the problem."""
    try:
        data = orjson.loads(body)
    except orjson.JSONDecodeError as exc:
        raise InvalidProfile(f"the body is not JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise InvalidProfile(f"a camera profile is a JSON object, got {type(data).__name__}")
    given = data.setdefault("id", camera_id)
    if given != camera_id:
        raise InvalidProfile(f"id: {given!r} does not match the camera id {camera_id!r} "
                             "of the URL (leave it out)")
    try:
        profile = CameraProfile.model_validate(data)
        profile.geometry()
    except ValidationError as exc:
        raise InvalidProfile(validation_detail(exc)) from exc
    except ValueError as exc:
        raise InvalidProfile(str(exc)) from exc
    return profile


@router.put(
    "/{camera_id}", response_model=CameraSummary, status_code=200,
    responses={201: {"model": CameraSummary, "description": "camera added"},
               401: ERRORS[401], 422: {**ERRORS[422], "description": "invalid profile"}},
    openapi_extra={"requestBody": {"required": True, "description": "A camera profile",
                                   "content": {"application/json": {"schema": {
                                       "type": "object"}}}}},
    summary="Add or replace a camera: profile validated, written atomically, loaded live",
)
async def put_camera(camera_id: CameraId, request: Request, service: Service) -> Response:
    profile = parse_profile(await read_limited(request, _MAX_PROFILE_BYTES), camera_id)
    live_of(request).supervisor.check(profile)
    spec = detector_spec(profile, service.settings.model)
    if not spec.model.is_file():
        raise InvalidProfile(f"detector.model: no model file at {str(spec.model)!r}")
    folder = service.settings.calibrations
    existed = camera_id in service.cameras
    await asyncio.to_thread(save_profile, profile, folder / f"{camera_id}.json", backup=True)
    live = live_of(request)
    await reload(live, service)
    entry = service.lookup(camera_id)
    body = summarise(entry, live.supervisor.status(camera_id)).model_dump(mode="json")
    return Response(orjson.dumps(body), status_code=200 if existed else 201,
                    media_type="application/json")


@router.delete(
    "/{camera_id}", status_code=204, responses={404: ERRORS[404], 401: ERRORS[401]},
    summary="Remove a camera (its profile file is kept as <id>.json.bak); its source stops",
)
async def delete_camera(camera_id: CameraId, request: Request, service: Service) -> Response:
    entry = service.lookup(camera_id)
    if entry.path is not None and entry.path.exists():
        await asyncio.to_thread(shutil.move, entry.path, entry.path.with_name(
            entry.path.name + ".bak"))
    await reload(live_of(request), service)
    return Response(status_code=204)


@router.post(
    "/reload", response_model=ReloadReport, responses={401: ERRORS[401]},
    summary="Read the calibrations folder again (as SIGHUP does)",
)
async def reload_cameras(request: Request, service: Service) -> dict[str, Any]:
    report = await reload(live_of(request), service)
    return {"cameras": list(report.cameras), "errors": report.errors,
            "added": list(report.added), "changed": list(report.changed),
            "removed": list(report.removed)}

"""Camera management without a restart: PUT/DELETE /cameras/{id}, POST /cameras/reload.

The calibrations folder stays the one source of truth: PUT validates a profile and writes
it there atomically (the previous file kept as ``<id>.json.bak``, the older ones as
``.bak.1`` … up to MOHE_PROFILE_HISTORY versions), DELETE removes the file (kept as ``.bak``
too), and both then reload the folder, which is also what ``POST /cameras/reload`` and
SIGHUP do; one change runs at a time (`app.api.changes.change`). A profile that does not
validate, or whose detector session cannot be loaded, is refused with 422 naming the field
(409 over MOHE_MAX_SESSIONS), before anything is written, so the running camera keeps its
profile. Validation and session loading run off the event loop.
"""

from __future__ import annotations

import asyncio
from typing import Annotated, Any

import orjson
from fastapi import APIRouter, Path, Request
from fastapi.responses import Response
from pydantic import BaseModel

from app.api.changes import change, reload
from app.api.deps import Authorized, Service
from app.api.routes.cameras import summarise
from app.api.routes.estimate import ERRORS
from app.api.runtime import runtime_of
from app.api.uploads import read_limited
from app.camera.edit import ProfileChangeError, apply_change
from app.camera.profile import CameraProfile
from app.camera.store import MAX_PROFILE_BYTES, keep_version, save_profile
from app.core.errors import MoheError, UnknownCamera
from app.pipeline.detector_sessions import detector_spec
from app.schemas import CameraSummary

router = APIRouter(prefix="/cameras", tags=["cameras"], dependencies=[Authorized])

#: A camera id is a file stem in the calibrations folder: no path separators, no dot first.
CAMERA_ID = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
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
        profile = apply_change(None, data).profile
    except ProfileChangeError as exc:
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
    raw = await read_limited(request, MAX_PROFILE_BYTES)
    profile = await asyncio.to_thread(parse_profile, raw, camera_id)
    runtime_of(request).supervisor.check(profile)
    spec = detector_spec(profile, service.settings.model)
    settings = service.settings
    path = settings.calibrations / f"{camera_id}.json"

    def write() -> bool:
        # Under the change lock: the session is loaded (or refused) before the file is written.
        existed = camera_id in service.cameras
        service.reserve_session(spec, camera_id)
        save_profile(profile, path, backup=True, keep=settings.profile_history)
        return existed

    runtime = runtime_of(request)
    done = await change(runtime, service, write)
    entry = done.cameras[camera_id]  # as this PUT left it, whatever came after
    body = summarise(entry, runtime.supervisor.status(camera_id)).model_dump(mode="json")
    return Response(orjson.dumps(body), status_code=200 if done.result else 201,
                    media_type="application/json")


@router.delete(
    "/{camera_id}", status_code=204, responses={404: ERRORS[404], 401: ERRORS[401]},
    summary="Remove a camera (its profile file is kept as <id>.json.bak); its source stops",
)
async def delete_camera(camera_id: CameraId, request: Request, service: Service) -> Response:
    settings = service.settings
    path = settings.calibrations / f"{camera_id}.json"

    def write() -> None:
        # Any profile file in the folder can go, loaded or not (a camera in error too).
        if not path.is_file() and camera_id not in service.cameras:
            service.lookup(camera_id)  # 404 naming the known cameras
            raise UnknownCamera(f"unknown camera {camera_id!r}")
        keep_version(path, keep=settings.profile_history, move=True)

    await change(runtime_of(request), service, write)
    return Response(status_code=204)


@router.post(
    "/reload", response_model=ReloadReport, responses={401: ERRORS[401]},
    summary="Read the calibrations folder again (as SIGHUP does)",
)
async def reload_cameras(request: Request, service: Service) -> dict[str, Any]:
    report = await reload(runtime_of(request), service)
    return {"cameras": list(report.cameras), "errors": report.errors,
            "added": list(report.added), "changed": list(report.changed),
            "removed": list(report.removed)}

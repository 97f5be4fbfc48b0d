"""GET /cameras…: what fleet dashboards read."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import orjson
from fastapi import APIRouter, Request
from fastapi.responses import Response

from app.api.deps import Authorized, Service
from app.api.fleet import fleet_of
from app.api.routes.estimate import ERRORS
from app.api.runtime import runtime_of
from app.core.errors import MoheError
from app.pipeline.camera_registry import CameraEntry
from app.schemas import CameraList, CameraSummary, EstimateResponse

router = APIRouter(prefix="/cameras", tags=["cameras"], dependencies=[Authorized])


class NoResultYet(MoheError):
    status = 404
    code = "no_result_yet"


def redact_paths(text: str | None, path: Path | None) -> str | None:
    """``text`` with the profile's path shown as its file name: clients learn why a profile
    failed, not where the host keeps its files."""
    if text is None or path is None:
        return text
    for where in (str(path.resolve()), str(path), str(path.resolve().parent), str(path.parent)):
        if where not in (".", ""):
            text = text.replace(where, path.name if where.endswith(path.name) else "…")
    return text


def summarise(
    entry: CameraEntry, source: dict[str, Any] | None = None, owner: str | None = None
) -> CameraSummary:
    """A camera's profile summary, status and counters; ``source`` its pulled source's
    status (URL masked), when it has one; ``owner`` the replica pulling it (fleet mode)."""
    profile = entry.profile
    base: dict[str, Any] = {
        "id": entry.id,
        "status": entry.status,
        "error": redact_paths(entry.error, entry.path),
        "frames_processed": entry.frames_processed,
        "frames_dropped": entry.frames_dropped,
        "fps_recent": entry.fps_recent(),
        "model": entry.model_name,
        "source": source,
        "owner": owner,
    }
    if profile is not None:
        base.update(
            image_size=list(profile.image_size),
            ground=profile.ground.kind,
            default_method=profile.geometry().default_method,
            classes=list(profile.classes) if profile.classes is not None else None,
            confidence=profile.confidence,
            input_mode=profile.detector.input_mode if profile.detector else None,
        )
    return CameraSummary(**base)


@router.get("", response_model=CameraList, summary="Every camera with its status")
async def list_cameras(request: Request, service: Service) -> CameraList:
    sources = runtime_of(request).supervisor
    cameras = service.cameras
    fleet = fleet_of(request)
    if fleet is not None:  # the owner's view, from any replica
        owners, shown = await fleet.owners(list(cameras))
        return CameraList(default_camera=service.default_camera, cameras=[
            summarise(e, shown.get(e.id), owners.get(e.id)) for e in cameras.values()])
    return CameraList(
        default_camera=service.default_camera,
        cameras=[summarise(e, sources.status(e.id)) for e in cameras.values()],
    )


@router.get(
    "/{camera_id}", response_model=CameraSummary, responses={404: ERRORS[404]},
    summary="One camera's profile summary, status, frames processed, recent fps, source",
)
async def get_camera(camera_id: str, request: Request, service: Service) -> CameraSummary:
    entry = service.lookup(camera_id)
    fleet = fleet_of(request)
    if fleet is not None:
        owners, shown = await fleet.owners([camera_id])
        return summarise(entry, shown.get(camera_id), owners.get(camera_id))
    return summarise(entry, runtime_of(request).supervisor.status(camera_id))


@router.get(
    "/{camera_id}/latest", response_model=EstimateResponse, responses={404: ERRORS[404]},
    summary="The most recent result of this camera (from /estimate or /stream)",
)
async def latest(camera_id: str, service: Service) -> Response:
    entry = service.camera(camera_id)
    if entry.latest is None:
        raise NoResultYet(f"camera {camera_id!r} has processed no frame yet")
    return Response(orjson.dumps(entry.latest), media_type="application/json")

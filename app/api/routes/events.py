"""WS /events (live events) and each camera's history: recent tracks and latest.jpg."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from typing import Annotated, Literal

import orjson
from fastapi import APIRouter, Query, Request, WebSocket
from fastapi.responses import Response
from starlette.websockets import WebSocketDisconnect, WebSocketState

from app.api.deps import Authorized, Service, service_of
from app.api.fleet import fleet_of
from app.api.headers import content_disposition
from app.api.latest_frames import LatestFrames
from app.api.routes.cameras import NoResultYet
from app.api.routes.estimate import ERRORS
from app.api.runtime import runtime_of
from app.api.tickets import accepted_subprotocol
from app.core.errors import MoheError
from app.events.hub import Subscription
from app.events.tracks import tracks_csv

router = APIRouter()
log = logging.getLogger("mohe")

_JPEG_200 = {"description": "The annotated frame",
             "content": {"image/jpeg": {"schema": {"type": "string", "format": "binary"}}}}
_CSV_200 = {"description": "Open tracks, then recently ended ones, newest first",
            "content": {"text/csv": {"schema": {"type": "string"}}}}


@router.get(
    "/cameras/{camera_id}/tracks", tags=["cameras"], dependencies=[Authorized],
    responses={404: ERRORS[404], 200: _CSV_200},
    summary="Recent tracks of this camera with their settled heights (JSON, or CSV)",
)
async def tracks(
    camera_id: str, request: Request, service: Service,
    format: Annotated[Literal["json", "csv"], Query(description="json or csv")] = "json",
) -> Response:
    entry = service.lookup(camera_id)
    rows = runtime_of(request).recorder.tracks(entry.id)
    fleet = fleet_of(request)
    if fleet is not None:  # ended tracks from every owner the camera had (Redis)
        rows = await fleet.tracks(entry.id, rows)
    if format == "csv":
        return Response(tracks_csv(rows), media_type="text/csv", headers={
            "Content-Disposition": content_disposition(f"{entry.id}-tracks.csv")})
    return Response(orjson.dumps({"camera": entry.id, "tracks": rows}),
                    media_type="application/json")


@router.get(
    "/cameras/{camera_id}/latest.jpg", tags=["cameras"], dependencies=[Authorized],
    responses={404: ERRORS[404], 200: _JPEG_200}, response_class=Response,
    summary="The latest measured frame of this camera, annotated",
)
async def latest_jpeg(camera_id: str, request: Request, service: Service) -> Response:
    entry = service.lookup(camera_id)
    frames: LatestFrames = request.app.state.frames
    got = await asyncio.to_thread(frames.jpeg, entry.id, annotated=True, width=0)
    if got is None:
        raise NoResultYet(f"camera {entry.id!r} has measured no frame yet")
    return Response(got[0], media_type="image/jpeg", headers={"Cache-Control": "no-store"})


async def _send_events(websocket: WebSocket, sub: Subscription) -> None:
    reported = 0
    while (event := await sub.get()) is not None:
        if sub.dropped > reported:
            await websocket.send_text(orjson.dumps(
                {"type": "dropped", "count": sub.dropped - reported, "total": sub.dropped}
            ).decode())
            reported = sub.dropped
        await websocket.send_text(orjson.dumps(event).decode())


@router.websocket("/events")
async def events(websocket: WebSocket, camera: str | None = None) -> None:
    """Live events: ``frame`` summaries and ``track`` events (README, "Events")."""
    service = service_of(websocket)
    # The API key (or a single-use ticket) was checked at the handshake (app.api.guard).
    await websocket.accept(subprotocol=accepted_subprotocol(websocket))
    try:
        if camera is not None:
            service.lookup(camera)
    except MoheError as exc:
        await websocket.close(code=4000 + exc.status, reason=exc.detail[:120])
        return
    fleet = fleet_of(websocket)  # in a fleet: every replica's events, from Redis
    hub = fleet.events_hub if fleet is not None else runtime_of(websocket).hub
    sub = hub.subscribe(camera)
    await websocket.send_text(orjson.dumps(
        {"type": "subscribed", "camera": camera, "queue_size": hub.queue_size}
    ).decode())
    sender = asyncio.create_task(_send_events(websocket, sub))
    try:
        # Nothing is expected from the client; this notices it leaving.
        while (await websocket.receive())["type"] != "websocket.disconnect":
            pass
    except WebSocketDisconnect:
        pass
    finally:
        hub.unsubscribe(sub)
        sender.cancel()
        with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect, RuntimeError,
                                 OSError):
            await sender
        if websocket.client_state == WebSocketState.CONNECTED:
            with contextlib.suppress(Exception):
                await websocket.close()

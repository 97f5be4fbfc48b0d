"""The web UI: pages at / and /ui/, WebSocket tickets, and the latest frame as JPEG.

The pages are static files shipped inside the package (app/web/static): no CDN, no build
step, so they work on an offline camera network. They are public (they hold no data); every
request they make for data carries the API key the user typed, kept in sessionStorage.
"""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Query, Request
from fastapi.responses import FileResponse, Response
from starlette.staticfiles import StaticFiles
from starlette.types import Scope

from app import __version__
from app.api.deps import Authorized, Service, service_of
from app.api.latest_frames import LatestFrames
from app.api.tickets import ANY_ROUTE, SUBPROTOCOL, TICKET_PREFIX, tickets_of
from app.core.errors import MoheError

STATIC = Path(__file__).resolve().parents[2] / "web" / "static"

#: The pages may talk to this server only: a page that tried another host would be blocked
#: by the browser (and the browser tests check that none tries).
CONTENT_SECURITY_POLICY = (
    "default-src 'self'; img-src 'self' blob: data:; media-src 'self' blob:; "
    "connect-src 'self'; style-src 'self'; script-src 'self'; frame-ancestors 'none'"
)
_PAGE_HEADERS = {
    "Content-Security-Policy": CONTENT_SECURITY_POLICY,
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
}

pages = APIRouter(include_in_schema=False)
router = APIRouter(tags=["web"], dependencies=[Authorized])


class NoFrameYet(MoheError):
    status = 404
    code = "no_frame_yet"


class UiFiles(StaticFiles):
    """The static assets, with the pages' security headers."""

    async def get_response(self, path: str, scope: Scope) -> Response:
        response = await super().get_response(path, scope)
        response.headers.update(_PAGE_HEADERS)
        return response


@pages.get("/")
async def index() -> FileResponse:
    """The fleet page."""
    return FileResponse(STATIC / "index.html", headers=_PAGE_HEADERS)


@pages.get("/web-config")
async def web_config(request: Request) -> dict[str, object]:
    """What a page needs before its first data request: whether to ask for the API key."""
    return {"auth": service_of(request).settings.api_key is not None, "version": __version__}


@router.post("/ws-ticket", summary="A single-use ticket for a browser WebSocket (30 s)")
async def ws_ticket(request: Request) -> dict[str, object]:
    """Open the socket with subprotocols ``["mohe", "mohe.ticket.<ticket>"]`` (on any
    replica of a fleet)."""
    book = tickets_of(request)
    ticket = await book.issue(ANY_ROUTE)
    return {
        "ticket": ticket,
        "protocols": [SUBPROTOCOL, TICKET_PREFIX + ticket],
        "expires_in_s": book.ttl_s,
    }


@router.get(
    "/cameras/{camera_id}/frame.jpg", tags=["cameras"],
    responses={200: {"content": {"image/jpeg": {}}}, 404: {"description": "no frame yet"}},
    summary="The camera's newest frame as JPEG, raw or annotated, optionally resized",
)
async def frame_jpeg(
    camera_id: str,
    request: Request,
    service: Service,
    annotated: Annotated[bool, Query(description="boxes and heights drawn")] = True,
    width: Annotated[int, Query(ge=0, le=8192, description="resize to this width, px")] = 0,
) -> Response:
    entry = service.lookup(camera_id)
    frames: LatestFrames = request.app.state.frames
    got = await asyncio.to_thread(frames.jpeg, entry.id, annotated=annotated, width=width)
    if got is None:
        raise NoFrameYet(f"camera {camera_id!r} has measured no frame yet")
    data, number = got
    return Response(data, media_type="image/jpeg",
                    headers={"X-Mohe-Frame": str(number), "Cache-Control": "no-store"})

"""FastAPI dependencies as Annotated aliases."""

from __future__ import annotations

import hmac
from typing import Annotated, Any

from fastapi import Depends, Request
from starlette.requests import HTTPConnection

from app.core.errors import MoheError
from app.pipeline.service import MeasureService


class Unauthorized(MoheError):
    """Missing or wrong API key (401)."""

    status = 401
    code = "unauthorized"


def service_of(conn: HTTPConnection) -> MeasureService:
    """The app's MeasureService (set by the lifespan)."""
    service: MeasureService = conn.app.state.mohe
    return service


async def get_service(request: Request) -> MeasureService:
    """Dependency form of `service_of` (async: no thread-pool hop per request)."""
    return service_of(request)


def presented_key(conn: HTTPConnection) -> str | None:
    """The key from ``X-API-Key`` or ``Authorization: Bearer …``."""
    key = conn.headers.get("x-api-key")
    if key:
        return key
    auth = conn.headers.get("authorization", "")
    scheme, _, token = auth.partition(" ")
    if scheme.lower() == "bearer" and token.strip():
        return token.strip()
    return None


def check_api_key(conn: HTTPConnection, expected: str | None) -> None:
    """Raise 401 unless the key matches; compared in constant time. No key set: open."""
    if expected is None:
        return
    key = presented_key(conn)
    if key is None:
        raise Unauthorized("missing API key: send X-API-Key or Authorization: Bearer <key>")
    if not hmac.compare_digest(key.encode("utf-8"), expected.encode("utf-8")):
        raise Unauthorized("wrong API key")


async def require_api_key(request: Request) -> None:
    """Dependency for every route but /healthz and /readyz."""
    check_api_key(request, service_of(request).settings.api_key)


Service = Annotated[MeasureService, Depends(get_service)]
Authorized = Depends(require_api_key)


def error_docs(texts: dict[int, str]) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` for error statuses: each the JSON error body, described."""
    from app.schemas import ErrorResponse

    return {code: {"model": ErrorResponse, "description": text} for code, text in texts.items()}

"""Liveness, readiness and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from app.api.deps import Authorized, Service
from app.api.fleet import fleet_of
from app.schemas import Health, Readiness

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, summary="Liveness: the process answers")
async def healthz() -> Health:
    return Health(status="ok")


@router.get(
    "/readyz", response_model=Readiness, responses={503: {"model": Readiness}},
    summary="Readiness: 503 until profiles and detector sessions are loaded and warmed",
)
async def readyz(request: Request, service: Service) -> JSONResponse:
    ready_count = sum(e.profile is not None for e in service.cameras.values())
    ready = service.ready
    detail = None if ready else "loading profiles and warming detector sessions"
    fleet = fleet_of(request)
    if ready and fleet is not None and not fleet.node.ready():
        ready, detail = False, "Redis (MOHE_REDIS_URL) is unreachable or not yet reached"
    body = Readiness(
        ready=ready,
        cameras_ready=ready_count,
        cameras_error=len(service.cameras) - ready_count,
        models=service.model_names(),
        detail=detail,
    )
    return JSONResponse(body.model_dump(), status_code=200 if ready else 503)


@router.get(
    "/metrics", dependencies=[Authorized], response_class=Response,
    summary="Prometheus text exposition",
)
async def metrics(service: Service) -> Response:
    return Response(generate_latest(service.metrics.registry), media_type=CONTENT_TYPE_LATEST)

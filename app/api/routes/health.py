"""Liveness, readiness and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from app.api.deps import Authorized, State
from app.api.schemas import Health, Readiness

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, summary="Liveness: the process answers")
async def healthz() -> Health:
    return Health(status="ok")


@router.get(
    "/readyz", response_model=Readiness, responses={503: {"model": Readiness}},
    summary="Readiness: 503 until profiles and detector sessions are loaded and warmed",
)
async def readyz(state: State) -> JSONResponse:
    ready_count = sum(e.profile is not None for e in state.cameras.values())
    body = Readiness(
        ready=state.ready,
        cameras_ready=ready_count,
        cameras_error=len(state.cameras) - ready_count,
        models=sorted({str(spec.model) for spec in state.detectors}),
        detail=None if state.ready else "loading profiles and warming detector sessions",
    )
    return JSONResponse(body.model_dump(), status_code=200 if state.ready else 503)


@router.get(
    "/metrics", dependencies=[Authorized], response_class=Response,
    summary="Prometheus text exposition",
)
async def metrics(state: State) -> Response:
    return Response(generate_latest(state.metrics.registry), media_type=CONTENT_TYPE_LATEST)

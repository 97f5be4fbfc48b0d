"""The one place the FastAPI app is built: create_app(settings) with its lifespan."""

from __future__ import annotations

import asyncio
import functools
import logging
from collections.abc import AsyncIterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager

import numpy as np
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from app import __version__
from app.api.metrics import Metrics
from app.api.observe import ObserveMiddleware
from app.api.routes import cameras, estimate, health, stream
from app.api.state import (
    DetectorLoader,
    DetectorSpec,
    ServiceState,
    TrackerLike,
    detector_spec,
    load_cameras,
)
from app.core.config import Settings, get_settings
from app.core.errors import MoheError
from app.geometry.profile import CameraProfile
from app.pipeline.estimate import DetectorLike

log = logging.getLogger("mohe")


def load_detector(spec: DetectorSpec, settings: Settings) -> DetectorLike:
    """The real ONNX Runtime detector for a spec (the default loader)."""
    from app.detection.detector import Detector

    if not spec.model.is_file():
        raise FileNotFoundError(
            f"detector model {str(spec.model)!r} not found (MOHE_MODEL); run `make model` "
            "or `mohe models fetch` to provision the embedded NanoDet model"
        )
    return Detector.from_path(
        spec.model, input_size=spec.input_size, intra_op_threads=settings.threads,
        providers=settings.providers or None,
    )


def default_tracker(profile: CameraProfile) -> TrackerLike:
    """A fresh per-stream height tracker, weighting frames by this camera's height."""
    from app.tracking.tracker import DEFAULT_CAMERA_HEIGHT_M, HeightTracker

    pose = profile.geometry().pose
    return HeightTracker(camera_height_m=pose.height_m if pose else DEFAULT_CAMERA_HEIGHT_M)


def build_state(settings: Settings, loader: DetectorLoader) -> ServiceState:
    """Load profiles and one detector session per distinct model (not yet warmed).

    Raises on a missing or broken model, and on a bad profile with MOHE_STRICT=1, so the
    server refuses to start with a clear message and a non-zero exit.
    """
    state = ServiceState(settings=settings, metrics=Metrics(), tracker_factory=default_tracker)
    state.cameras = load_cameras(settings.calibrations, strict=settings.strict)
    for entry in state.cameras.values():
        state.metrics.camera_up.labels(entry.id).set(1 if entry.profile is not None else 0)
        if entry.profile is None:
            continue
        spec = detector_spec(entry.profile, settings.model)
        if spec not in state.detectors:
            state.detectors[spec] = loader(spec, settings)
            state.metrics.model_info.labels(str(spec.model)).info(
                {"name": spec.model.stem, "version": __version__}
            )
        entry.detector = spec
        entry.model_name = spec.model.stem
    if settings.default_camera is not None:
        state.lookup(settings.default_camera)
        state.default_camera = settings.default_camera
    elif len(state.cameras) == 1:
        state.default_camera = next(iter(state.cameras))
    state.executor = ThreadPoolExecutor(
        max_workers=settings.inference_workers, thread_name_prefix="mohe-infer"
    )
    state.admission = asyncio.Semaphore(settings.inference_workers + 1)
    return state


def warm_up(state: ServiceState) -> None:
    """One detector run per camera at its own frame size and input mode; then ready."""
    for entry in state.cameras.values():
        if entry.profile is None:
            continue
        width, height = entry.profile.image_size
        mode = entry.profile.detector.input_mode if entry.profile.detector else None
        blank = np.zeros((height, width, 3), np.uint8)
        state.detector_for(entry).detect(blank, input_mode=mode)
    state.ready = True


def _report_warm_up(url: str, future: asyncio.Future[None]) -> None:
    if future.cancelled():
        return
    exc = future.exception()
    if exc is not None:
        log.error("warm-up failed, the service stays not ready: %s", exc)
    else:
        log.info("mohe ready at %s (API docs at %s/docs)", url, url)


def _error(status: int, code: str, detail: str) -> JSONResponse:
    return JSONResponse({"error": code, "detail": detail}, status_code=status)


def create_app(
    settings: Settings | None = None,
    *,
    loader: DetectorLoader | None = None,
    state: ServiceState | None = None,
) -> FastAPI:
    """The service. ``loader`` builds a detector per model file (tests pass stand-ins);
    ``state`` is one already built by `build_state` (`mohe serve` builds it before uvicorn
    starts, so a startup failure is one clear line and an exit code, not a traceback)."""
    settings = settings or get_settings()
    metrics_holder: dict[str, ServiceState] = {}
    prepared = state

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        state = prepared or build_state(settings, loader or load_detector)
        app.state.mohe = state
        metrics_holder["state"] = state
        loaded = sum(e.profile is not None for e in state.cameras.values())
        log.info(
            "mohe loaded %d camera(s) (%d in error), %d model(s), default camera %s; warming up",
            loaded, len(state.cameras) - loaded, len(state.detectors), state.default_camera,
        )
        # /healthz answers at once; /readyz says 503 until every session has run once.
        warming = asyncio.get_running_loop().run_in_executor(state.executor, warm_up, state)
        url = f"http://{settings.host}:{settings.port}"
        warming.add_done_callback(functools.partial(_report_warm_up, url))
        try:
            yield
        finally:
            if state.executor is not None:
                state.executor.shutdown(wait=False, cancel_futures=True)

    app = FastAPI(
        title="mohe",
        version=__version__,
        summary="Metric height of objects from a single camera (MOHE-Net).",
        lifespan=lifespan,
    )
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware, allow_origins=settings.cors_origins, allow_methods=["GET", "POST"],
            allow_headers=["*"], expose_headers=["X-Mohe-Result", "X-Request-ID"],
        )

    def current_metrics() -> Metrics | None:
        state = metrics_holder.get("state")
        return state.metrics if state is not None else None

    app.add_middleware(ObserveMiddleware, metrics=current_metrics)

    @app.exception_handler(MoheError)
    async def mohe_error(request: Request, exc: MoheError) -> JSONResponse:
        response = _error(exc.status, exc.code, exc.detail)
        if exc.status == 401:
            # RFC 9110 §11.6.1: a 401 names the scheme to retry with (X-API-Key works too).
            response.headers["WWW-Authenticate"] = 'Bearer realm="mohe"'
        return response

    @app.exception_handler(RequestValidationError)
    async def invalid_option(request: Request, exc: RequestValidationError) -> JSONResponse:
        parts = []
        for err in exc.errors():
            where = ".".join(str(p) for p in err.get("loc", ()) if p not in ("query", "path"))
            parts.append(f"{where}: {err.get('msg')} (got {err.get('input')!r})")
        return _error(422, "invalid_option", "; ".join(parts) or "invalid request")

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        return _error(exc.status_code, code, str(exc.detail))

    @app.exception_handler(Exception)
    async def internal_error(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return _error(500, "internal_error", f"{type(exc).__name__} (see the server log)")

    app.include_router(estimate.router)
    app.include_router(stream.router)
    app.include_router(cameras.router)
    app.include_router(health.router)
    return app

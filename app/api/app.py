"""The one place the FastAPI app is built: create_app(settings) with its lifespan."""

from __future__ import annotations

import asyncio
import functools
import gc
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app import __version__
from app.api.access_log import AccessLogMiddleware, printable
from app.api.changes import reload, unwatch_sighup, watch_sighup
from app.api.fleet import FleetWiring, ReplicaHeader, fleet_settings
from app.api.guard import GuardMiddleware, error_json
from app.api.latest_frames import LatestFrames
from app.api.routes import (
    calibration,
    cameras,
    estimate,
    events,
    geometry,
    health,
    manage,
    measure,
    stream,
    web,
)
from app.api.runtime import Runtime, build_runtime, close_runtime
from app.api.tickets import TicketBook
from app.calibration.session import CalibrationSessions
from app.core.config import Settings, get_settings
from app.core.errors import MoheError, error_body, validation_detail
from app.core.hangup import hold_hangups, holding_hangups, take_hangup
from app.core.memory import TRIMMER
from app.core.metrics import Metrics
from app.pipeline.detector_sessions import DetectorLoader, load_detector
from app.pipeline.service import MeasureService

log = logging.getLogger("mohe")

DOCS_ASSETS = "/docs-assets"


def build_service(settings: Settings, loader: DetectorLoader = load_detector) -> MeasureService:
    """Load profiles and one detector session per distinct model (not yet warmed).

    Raises on a missing or broken model, and on a bad profile with MOHE_STRICT=1, so the
    server refuses to start with a clear message and a non-zero exit.
    """
    service = MeasureService(settings, loader=loader)
    report = service.load()
    log.info("mohe loaded %s, %d model(s), default camera %s",
             report.summary(), len(service.detectors), service.default_camera)
    return service


def _report_warm_up(url: str, future: asyncio.Future[None]) -> None:
    if future.cancelled():
        return
    exc = future.exception()
    if exc is not None:
        log.error("warm-up failed, the service stays not ready: %s", exc)
    else:
        # What startup built and still holds (modules, settings, the sessions' Python side:
        # most of the heap's objects) is kept out of the cycle collector from here on, so a
        # collection, the trimmer's after each peak included, walks only what requests made
        # since: it holds the GIL (and the event loop) for about a millisecond instead of
        # ~50 ms. Startup's garbage is collected first; a session freed later goes by its
        # reference count, frozen or not.
        gc.collect()
        gc.freeze()
        log.info("mohe ready at %s (API docs at %s/docs)", url, url)


async def _start_sources(
    warming: asyncio.Future[None], runtime: Runtime, service: MeasureService
) -> None:
    """Pulled sources start once the detectors are warm (a failed warm-up starts none). A
    SIGHUP that came while the service started is applied now: the folder is read again."""
    try:
        await warming
    except Exception:
        return  # _report_warm_up has said why
    try:
        if take_hangup():
            log.info("SIGHUP received while starting: reading the calibrations folder again")
            await reload(runtime, service)
        else:
            await runtime.supervisor.sync()
    except Exception:
        log.exception("starting the pulled sources failed")


class UnhandledErrors:
    """An error no route handled: logged and answered with the JSON 500, not re-raised.

    Innermost of the app's middleware, so the request id, metrics and access log see the
    500. uvicorn closes any connection whose app raised, even after a complete answer, so
    an error that reached it would cost a keep-alive client its next request; only an
    answer already half sent (a stream) still ends the connection, the one way to end it.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = finished = False

        async def watched(message: Message) -> None:
            nonlocal started, finished
            if message["type"] == "http.response.start":
                started = True
            elif message["type"] == "http.response.body" and not message.get("more_body"):
                finished = True
            await send(message)

        try:
            await self.app(scope, receive, watched)
        except Exception as exc:
            if started and not finished:
                raise
            log.exception("unhandled error on %s %s", scope["method"], printable(scope["path"]))
            if finished:
                return  # after the answer (a background task): nothing more to send
            body = error_json("internal_error", f"{type(exc).__name__} (see the server log)")
            await send({"type": "http.response.start", "status": 500, "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
            ]})
            await send({"type": "http.response.body", "body": body})


def _error(status: int, code: str, detail: str) -> JSONResponse:
    return JSONResponse(error_body(code, detail), status_code=status)


def _offline_docs(app: FastAPI) -> None:
    """Swagger UI from the assets the swagger-ui-bundle package ships: /docs works on a
    camera network without internet access (FastAPI's default loads it from a CDN)."""
    from swagger_ui_bundle import swagger_ui_path

    app.mount(DOCS_ASSETS, StaticFiles(directory=str(swagger_ui_path)), name="docs-assets")

    @app.get("/docs", include_in_schema=False)
    async def docs() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title=f"{app.title} — API",
            swagger_js_url=f"{DOCS_ASSETS}/swagger-ui-bundle.js",
            swagger_css_url=f"{DOCS_ASSETS}/swagger-ui.css",
            swagger_favicon_url=f"{DOCS_ASSETS}/favicon-32x32.png",
        )


def create_app(
    settings: Settings | None = None,
    *,
    loader: DetectorLoader | None = None,
    service: MeasureService | None = None,
) -> FastAPI:
    """The service. ``loader`` builds a detector per model file (tests pass stand-ins);
    ``service`` is one already built by `build_service` (`mohe serve` builds it before
    uvicorn starts, so a startup failure is one clear line and an exit code)."""
    settings = fleet_settings(settings or get_settings())  # unchanged without MOHE_REDIS_URL
    holder: dict[str, MeasureService] = {}
    prepared = service

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        service = prepared or build_service(settings, loader or load_detector)
        app.state.mohe = service
        service.add_listener(app.state.frames)
        # Calibrations in progress collect from every frame their camera measures.
        app.state.calibrations = CalibrationSessions()
        service.add_listener(app.state.calibrations.on_result)
        holder["service"] = service
        app.state.runtime = runtime = build_runtime(service, settings)
        runtime.forgetters.append(app.state.frames.forget)  # a removed camera's kept frame
        runtime.hub.bind(asyncio.get_running_loop())
        # /healthz answers at once; /readyz says 503 until every session has run once.
        warming = asyncio.get_running_loop().run_in_executor(service.executor, service.warm_up)
        url = f"http://{settings.host}:{settings.port}"
        warming.add_done_callback(functools.partial(_report_warm_up, url))
        TRIMMER.enabled = settings.malloc_trim and TRIMMER.supported
        trimming = asyncio.create_task(TRIMMER.run())  # RSS back to the OS after peaks
        fleet = None
        if settings.redis_url:  # fleet mode: profiles in Redis, sources by lease
            app.state.fleet = fleet = FleetWiring.build(settings, service, runtime)
            fleet.start(warming)
        sources = asyncio.create_task(_start_sources(warming, runtime, service))
        watch_sighup(runtime, service)  # from here on SIGHUP reloads (app.core.hangup before)
        try:
            yield
        finally:
            trimming.cancel()
            sources.cancel()
            unwatch_sighup()
            if fleet is not None:
                await fleet.stop()  # SIGTERM: the leases go at once, others take over
            await close_runtime(runtime)
            if holding_hangups():
                hold_hangups()  # a SIGHUP while shutting down must not cut the shutdown short
            service.close()

    app = FastAPI(
        title="mohe",
        version=__version__,
        summary="Metric height of objects from a single camera (MOHE-Net).",
        lifespan=lifespan,
        docs_url=None,
    )
    _offline_docs(app)
    app.add_middleware(UnhandledErrors)  # innermost: added first
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware, allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST", "PUT", "DELETE"], allow_headers=["*"],
            expose_headers=["X-Mohe-Result", "X-Request-ID"],
        )

    def current_metrics() -> Metrics | None:
        service = holder.get("service")
        return service.metrics if service is not None else None

    app.add_middleware(AccessLogMiddleware, metrics=current_metrics)
    # Outermost: HEAD as GET, WebSocket admission and limits before anything else runs.
    tickets = TicketBook()  # the guard redeems browser sockets' single-use tickets
    app.add_middleware(
        GuardMiddleware, settings=settings, metrics=current_metrics, tickets=tickets
    )
    if settings.redis_url and settings.replica_id:
        app.add_middleware(ReplicaHeader, replica_id=settings.replica_id)  # every answer

    @app.exception_handler(MoheError)
    async def mohe_error(request: Request, exc: MoheError) -> JSONResponse:
        response = _error(exc.status, exc.code, exc.detail)
        if exc.status == 401:
            # RFC 9110 §11.6.1: a 401 names the scheme to retry with (X-API-Key works too).
            response.headers["WWW-Authenticate"] = 'Bearer realm="mohe"'
        return response

    @app.exception_handler(RequestValidationError)
    async def invalid_option(request: Request, exc: RequestValidationError) -> JSONResponse:
        return _error(422, "invalid_option", validation_detail(exc.errors()))

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        response = _error(exc.status_code, code, str(exc.detail))
        response.headers.update(exc.headers or {})  # Allow on a 405 (RFC 9110 §15.5.6)
        return response

    @app.exception_handler(Exception)
    async def internal_error(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return _error(500, "internal_error", f"{type(exc).__name__} (see the server log)")

    app.include_router(estimate.router)
    app.include_router(measure.router)
    app.include_router(stream.router)
    app.include_router(manage.router)
    app.include_router(cameras.router)
    app.include_router(calibration.router)
    app.include_router(events.router)
    app.include_router(health.router)
    app.include_router(geometry.router)
    app.include_router(web.router)
    app.include_router(web.pages)
    app.mount("/ui", web.UiFiles(directory=web.STATIC), name="ui")
    app.state.tickets = tickets
    app.state.frames = LatestFrames()
    app.state.fleet = None
    return app

"""Request ids, access log lines and HTTP metrics, as a plain ASGI middleware.

A plain ASGI wrapper rather than Starlette's BaseHTTPMiddleware: it adds no task group or
body streaming per request, so the service's own cost per frame stays small.
"""

from __future__ import annotations

import logging
import time
import uuid
from collections.abc import Callable

from starlette.datastructures import MutableHeaders
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.core.metrics import Metrics

log = logging.getLogger("mohe")


def printable(text: str) -> str:
    """``text`` with control characters (CR, LF, NUL, …) and non-ASCII escaped: log-safe."""
    if text.isascii() and text.isprintable():
        return text
    return text.encode("unicode_escape").decode("ascii")


def _request_id(scope: Scope) -> str:
    """The client's X-Request-ID when it is short printable ASCII, else a fresh one."""
    for name, value in scope.get("headers", ()):
        if name == b"x-request-id":
            text: str = bytes(value).decode("latin-1")
            if 0 < len(text) <= 64 and text.isascii() and text.isprintable():
                return text
            break
    return uuid.uuid4().hex


def _route_template(scope: Scope) -> str:
    """The matched route's template for the metrics label, from what the router wrote into
    this scope: an API route names itself; a plain route (/openapi.json) has a fixed path;
    a mount (/docs-assets) is its prefix; nothing matched is "unmatched"."""
    route = scope.get("route")
    if route is not None:
        return str(getattr(route, "path", "unmatched"))
    if scope.get("endpoint") is None:
        return "unmatched"
    mount = scope.get("root_path", "")
    return f"{mount}/{{path}}" if mount else str(scope["path"])


class AccessLogMiddleware:
    """Echo X-Request-ID, count requests by route template and status, log one line each."""

    def __init__(self, app: ASGIApp, metrics: Callable[[], Metrics | None]) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        request_id = _request_id(scope)
        status = 500
        start = time.perf_counter()

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                MutableHeaders(scope=message).append("X-Request-ID", request_id)
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        finally:
            elapsed = time.perf_counter() - start
            template = _route_template(scope)
            metrics = self.metrics()
            if metrics is not None:
                metrics.requests.labels(template, scope["method"], str(status)).inc()
                metrics.request_seconds.labels(template).observe(elapsed)
            # The path only: no query string, no headers, so no key can reach the log; control
            # characters escaped (a %0A in the path must not forge a second log line).
            log.info(
                "request_id=%s %s %s %d %.1fms",
                request_id, scope["method"], printable(scope["path"]), status, elapsed * 1000,
            )

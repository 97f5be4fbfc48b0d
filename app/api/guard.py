"""What one client may cost the app, enforced before routes run (issue 16).

``GuardMiddleware`` (outermost ASGI layer of the app):

- HEAD is answered as GET without a body (RFC 9110 §9.3.2), so uptime monitors that probe
  ``/healthz``, ``/readyz`` or ``/cameras`` with HEAD get 200, not 405.
- WebSockets are refused at the handshake, before ``websocket.accept``, so a refused client
  never gets a frame read: a missing or wrong API key (401), more than ``MOHE_MAX_STREAMS``
  open streams (503) or more than ``MOHE_MAX_STREAMS_PER_CLIENT`` from one address (429). The
  refusal is an HTTP response with the service's JSON error body.
- On an open stream: a text message over ``MOHE_STREAM_MAX_TEXT_KB`` closes it with 1009
  before anything parses it; no message for ``MOHE_STREAM_IDLE_TIMEOUT_S`` closes it with
  4408. Both count in ``mohe_limit_refusals_total{limit}``.

"""

from __future__ import annotations

import asyncio
import contextlib
from collections import Counter
from collections.abc import Callable

import orjson
from starlette.requests import HTTPConnection
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.api.tickets import TicketBook, check_websocket_auth
from app.core.config import Settings
from app.core.errors import MoheError, error_body
from app.core.memory import note_peak
from app.core.metrics import Metrics

#: Close code for a stream that sent nothing for too long: 4000 + 408 Request Timeout.
CLOSE_IDLE = 4408
CLOSE_TOO_BIG = 1009


class TooManyStreams(MoheError):
    """Over the overall stream limit (503) or the per-address one (429)."""

    status = 503
    code = "too_many_streams"


class StreamSlots:
    """Open streams overall and per client address, with the two limits."""

    def __init__(self, total: int, per_client: int) -> None:
        self.total = total
        self.per_client = per_client
        self.open: Counter[str] = Counter()

    def take(self, client: str) -> None:
        """Count one more stream from ``client``; TooManyStreams over either limit."""
        if sum(self.open.values()) >= self.total:
            raise TooManyStreams(
                f"{self.total} streams are open, the most this server takes "
                "(MOHE_MAX_STREAMS); retry later"
            )
        if self.open[client] >= self.per_client:
            raise TooManyStreams(
                f"{self.per_client} streams are already open from {client}, the most one "
                "address may hold (MOHE_MAX_STREAMS_PER_CLIENT)",
                code="too_many_streams_per_client", status=429,
            )
        self.open[client] += 1

    def give_back(self, client: str) -> None:
        self.open[client] -= 1
        if self.open[client] <= 0:
            del self.open[client]


def error_json(code: str, detail: str) -> bytes:
    """The service's JSON error body, encoded."""
    return orjson.dumps(error_body(code, detail))


class GuardMiddleware:
    """HEAD as GET, and WebSocket admission and limits; see the module docstring."""

    def __init__(
        self,
        app: ASGIApp,
        *,
        settings: Settings,
        metrics: Callable[[], Metrics | None],
        tickets: TicketBook,
    ) -> None:
        self.app = app
        self.settings = settings
        self.tickets = tickets
        self.metrics = metrics
        self.slots = StreamSlots(settings.max_streams, settings.max_streams_per_client)

    def refused(self, limit: str) -> None:
        """Count one refusal by ``limit`` in mohe_limit_refusals_total."""
        metrics = self.metrics()
        if metrics is not None:
            metrics.limit_refusals.labels(limit).inc()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] == "HEAD":
            await self._head(scope, receive, send)
        elif scope["type"] == "websocket":
            await self._websocket(scope, receive, send)
        else:
            await self.app(scope, receive, send)

    async def _head(self, scope: Scope, receive: Receive, send: Send) -> None:
        async def without_body(message: Message) -> None:
            if message["type"] == "http.response.body":
                message = {**message, "body": b""}
            await send(message)

        await self.app({**scope, "method": "GET"}, receive, without_body)

    async def _deny(self, receive: Receive, send: Send, scope: Scope, exc: MoheError) -> None:
        """Refuse the handshake with an HTTP response (a close before accept where the
        server lacks the denial-response extension: a bare 403)."""
        message = await receive()
        if message["type"] != "websocket.connect":
            return
        if "websocket.http.response" not in scope.get("extensions", {}):
            await send({"type": "websocket.close", "code": 4000 + exc.status})
            return
        body = error_json(exc.code, exc.detail)
        headers = [(b"content-type", b"application/json"),
                   (b"content-length", str(len(body)).encode())]
        if exc.status == 401:
            headers.append((b"www-authenticate", b'Bearer realm="mohe"'))
        await send({"type": "websocket.http.response.start", "status": exc.status,
                    "headers": headers})
        await send({"type": "websocket.http.response.body", "body": body})

    async def _websocket(self, scope: Scope, receive: Receive, send: Send) -> None:
        client = scope["client"][0] if scope.get("client") else "unknown"
        try:
            check_websocket_auth(HTTPConnection(scope), self.settings.api_key, self.tickets)
            self.slots.take(client)
        except MoheError as exc:
            self.refused("auth" if exc.status == 401 else exc.code.removeprefix("too_many_"))
            await self._deny(receive, send, scope, exc)
            return
        closed = False
        text_limit = int(self.settings.stream_max_text_kb * 1024)
        idle_s = self.settings.stream_idle_timeout_s

        async def close(code: int, reason: str, limit: str) -> Message:
            nonlocal closed
            self.refused(limit)
            closed = True
            with contextlib.suppress(Exception):
                await send({"type": "websocket.close", "code": code, "reason": reason[:120]})
            return {"type": "websocket.disconnect", "code": code}

        async def guarded_receive() -> Message:
            if closed:
                return {"type": "websocket.disconnect", "code": 1000}
            try:
                message = await asyncio.wait_for(receive(), idle_s)
            except TimeoutError:
                return await close(
                    CLOSE_IDLE, f"no message for {idle_s:g} s (MOHE_STREAM_IDLE_TIMEOUT_S)",
                    "stream_idle",
                )
            text = message.get("text")
            if text is not None and len(text) > text_limit:
                return await close(
                    CLOSE_TOO_BIG,
                    f"text message of {len(text)} characters is over the {text_limit}-byte "
                    "limit (MOHE_STREAM_MAX_TEXT_KB)",
                    "stream_text_size",
                )
            if message.get("bytes") is not None and len(message["bytes"]) > 1 << 20:
                note_peak()
            return message

        async def guarded_send(message: Message) -> None:
            if not closed:
                await send(message)

        try:
            await self.app(scope, guarded_receive, guarded_send)
        finally:
            self.slots.give_back(client)
            note_peak()  # its buffers (up to MOHE_STREAM_MAX_MESSAGE_MB each) are freed now

"""What one client may cost the app, and who may ask, enforced before routes run.

``GuardMiddleware`` (outermost ASGI layer of the app):

- Each request and stream names its client address to the frame admission
  (`app.pipeline.schedule.CLIENT`), which shares its slots fairly between addresses.
- HEAD is answered as GET without a body (RFC 9110 §9.3.2), so uptime monitors that probe
  ``/healthz``, ``/readyz`` or ``/cameras`` with HEAD get 200, not 405.
- Cross-site requests are refused (403 ``cross_site_request``): a POST, PUT, PATCH or DELETE
  and every WebSocket handshake whose ``Origin`` is neither the service's own (its ``Host``
  or ``X-Forwarded-Host``) nor listed in ``MOHE_CORS_ORIGINS``, or that the browser marks
  ``Sec-Fetch-Site: cross-site`` / ``same-site`` without such an origin. A page on another
  site (or another port) could otherwise drive the API from a visitor's browser, keyless
  by default: a no-CORS POST needs no preflight. Clients that are not browsers (curl, the
  Python client) send neither header and pass.
- WebSockets are refused at the handshake, before ``websocket.accept``, so a refused client
  never gets a frame read: a missing or wrong API key or ticket (401), a ticket the fleet's
  Redis cannot check (503 ``ticket_store_unavailable``), more than ``MOHE_MAX_STREAMS``
  open streams (503) or more than ``MOHE_MAX_STREAMS_PER_CLIENT`` from one address (429).
  ``/events`` consumers count apart, up to ``MOHE_MAX_EVENT_CONSUMERS`` (503). The refusal
  is an HTTP response with the service's JSON error body.
- On an open stream: a text message over ``MOHE_STREAM_MAX_TEXT_KB`` closes it with 1009
  before anything parses it; no message for ``MOHE_STREAM_IDLE_TIMEOUT_S`` closes it with
  4408. Both count in ``mohe_limit_refusals_total{limit}``. An ``/events`` consumer sends
  nothing by design, so it has no idle timeout: the server's keepalive pings
  (``MOHE_WS_PING_INTERVAL_S``) end one whose peer is gone.

"""

from __future__ import annotations

import asyncio
import contextlib
from collections import Counter
from collections.abc import Callable, Iterable
from urllib.parse import urlsplit

import orjson
from starlette.datastructures import Headers
from starlette.requests import HTTPConnection
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.api.access_log import printable
from app.api.tickets import LocalTickets, TicketBook, Tickets, check_websocket_auth, tickets_of
from app.core.config import Settings
from app.core.errors import MoheError, error_body
from app.core.memory import note_peak
from app.core.metrics import Metrics
from app.pipeline.schedule import CLIENT

#: Close code for a stream that sent nothing for too long: 4000 + 408 Request Timeout.
CLOSE_IDLE = 4408
CLOSE_TOO_BIG = 1009


class TooManyStreams(MoheError):
    """Over the overall stream limit (503) or the per-address one (429)."""

    status = 503
    code = "too_many_streams"


class CrossSiteRequest(MoheError):
    """A browser request from a page of another origin (403)."""

    status = 403
    code = "cross_site_request"


#: Methods that change state: these are checked for a cross-site origin.
UNSAFE_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
#: ``Sec-Fetch-Site`` values of a request the service's own pages (or a user) made.
OWN_SITES = frozenset({"same-origin", "none"})
_DEFAULT_PORTS = {"http": 80, "https": 443, "ws": 80, "wss": 443}


def _authority(hostport: str, scheme: str) -> tuple[str, int] | None:
    """(host, port) of ``host[:port]``, the port defaulting to ``scheme``'s; None if unfit."""
    try:
        parts = urlsplit(f"//{hostport.strip()}")
        port = parts.port
    except ValueError:
        return None
    if not parts.hostname:
        return None
    return parts.hostname.lower(), port or _DEFAULT_PORTS[scheme]


def is_own_origin(origin: str, hosts: Iterable[str]) -> bool:
    """True when ``origin`` (``scheme://host[:port]``) names one of ``hosts`` (``Host``
    header values), default ports filled in."""
    try:
        parts = urlsplit(origin)
    except ValueError:
        return False
    if parts.scheme not in _DEFAULT_PORTS or not parts.netloc:
        return False
    own = _authority(parts.netloc, parts.scheme)
    return own is not None and any(_authority(h, parts.scheme) == own for h in hosts)


def cross_site_refusal(headers: Headers, allowed_origins: Iterable[str]) -> str | None:
    """Why a browser request (these ``headers``) comes from a page it may not, else None.

    Allowed: no ``Origin`` and no ``Sec-Fetch-Site`` (not a browser); ``Sec-Fetch-Site``
    same-origin or none (the browser says the service's own page, or the user, made it); an
    ``Origin`` naming this service's ``Host`` (or ``X-Forwarded-Host``), or one listed in
    ``allowed_origins`` (``*`` allows any)."""
    site = headers.get("sec-fetch-site")
    if site is not None and site.strip().lower() in OWN_SITES:
        return None
    origin = headers.get("origin")
    if origin is None:
        if site is None:
            return None
        return (f"a {site[:20]} request without an Origin may not change anything here; "
                "list the page's origin in MOHE_CORS_ORIGINS")
    listed = {o.rstrip("/").lower() for o in allowed_origins}
    if "*" in listed or origin.rstrip("/").lower() in listed:
        return None
    hosts = headers.getlist("host") + [
        h for value in headers.getlist("x-forwarded-host") for h in value.split(",")
    ]
    if origin != "null" and is_own_origin(origin, hosts):
        return None
    shown = printable(origin[:80])
    return (f"requests from pages of origin {shown!r} are refused: it is not this "
            "service's origin and not listed in MOHE_CORS_ORIGINS")


class StreamSlots:
    """Open sockets overall and per client address, with the two limits (``/stream`` by
    default; ``/events`` has its own, with no per-address limit)."""

    def __init__(
        self, total: int, per_client: int | None, *, noun: str = "streams",
        total_setting: str = "MOHE_MAX_STREAMS", code: str = "too_many_streams",
    ) -> None:
        self.total = total
        self.per_client = per_client
        self.noun = noun
        self.total_setting = total_setting
        self.code = code
        self.open: Counter[str] = Counter()

    def take(self, client: str) -> None:
        """Count one more socket from ``client``; TooManyStreams over either limit."""
        if sum(self.open.values()) >= self.total:
            raise TooManyStreams(
                f"{self.total} {self.noun} are open, the most this server takes "
                f"({self.total_setting}); retry later", code=self.code,
            )
        if self.per_client is not None and self.open[client] >= self.per_client:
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
        self.event_slots = StreamSlots(
            settings.max_event_consumers, None, noun="/events consumers",
            total_setting="MOHE_MAX_EVENT_CONSUMERS", code="too_many_event_consumers",
        )

    def _tickets(self, conn: HTTPConnection) -> Tickets:
        """The fleet's shared tickets in fleet mode, else this process's book."""
        return tickets_of(conn) if "app" in conn.scope else LocalTickets(self.tickets)

    def refused(self, limit: str) -> None:
        """Count one refusal by ``limit`` in mohe_limit_refusals_total."""
        metrics = self.metrics()
        if metrics is not None:
            metrics.limit_refusals.labels(limit).inc()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] in ("http", "websocket"):
            # Whose frames these are: the admission shares its slots fairly by address.
            CLIENT.set(scope["client"][0] if scope.get("client") else None)
        if scope["type"] == "http" and scope["method"] == "HEAD":
            await self._head(scope, receive, send)
        elif scope["type"] == "websocket":
            await self._websocket(scope, receive, send)
        elif scope["type"] == "http" and scope["method"] in UNSAFE_METHODS:
            reason = cross_site_refusal(Headers(scope=scope), self.settings.cors_origins)
            if reason is None:
                await self.app(scope, receive, send)
            else:
                self.refused("cross_site")
                await self._forbid(send, reason)
        else:
            await self.app(scope, receive, send)

    async def _forbid(self, send: Send, reason: str) -> None:
        """Answer a cross-site request with the JSON 403 (nothing of the app runs)."""
        body = error_json(CrossSiteRequest.code, reason)
        await send({"type": "http.response.start", "status": 403, "headers": [
            (b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
            (b"vary", b"Origin"),
        ]})
        await send({"type": "http.response.body", "body": body})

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
        events = scope.get("path") == "/events"
        slots = self.event_slots if events else self.slots
        try:
            reason = cross_site_refusal(Headers(scope=scope), self.settings.cors_origins)
            if reason is not None:
                raise CrossSiteRequest(reason)
            conn = HTTPConnection(scope)
            await check_websocket_auth(conn, self.settings.api_key, self._tickets(conn))
            slots.take(client)
        except MoheError as exc:
            limit = {401: "auth", 403: "cross_site"}.get(exc.status)
            self.refused(limit or exc.code.removeprefix("too_many_").removesuffix("_unavailable"))
            await self._deny(receive, send, scope, exc)
            return
        closed = False
        text_limit = int(self.settings.stream_max_text_kb * 1024)
        # /events consumers send nothing: no idle timeout (keepalive pings find dead peers).
        idle_s = None if events else self.settings.stream_idle_timeout_s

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
                    CLOSE_IDLE, f"no message for {idle_s or 0:g} s (MOHE_STREAM_IDLE_TIMEOUT_S)",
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
            slots.give_back(client)
            note_peak()  # its buffers (up to MOHE_STREAM_MAX_MESSAGE_MB each) are freed now

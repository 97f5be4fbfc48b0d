"""The uvicorn server mohe runs under: its limits, and JSON for every error it answers itself.

uvicorn answers some requests before the app sees them: malformed HTTP, an over-long URL or
header block, a bad WebSocket handshake, an app that crashed before answering. Out of the
box those are text/plain and some limits do not exist. Two thin protocol subclasses fix that:

``GuardedH11Protocol`` (h11, not httptools: h11 bounds the header block while it buffers it)

- refuses a connection over ``MOHE_MAX_CONNECTIONS`` (503) or over
  ``MOHE_MAX_CONNECTIONS_PER_CLIENT`` from one address (429) at once;
- gives the request line and headers ``MOHE_HEADER_TIMEOUT_S`` to arrive (408), and a body
  ``MOHE_BODY_TIMEOUT_S`` from the end of its headers (408, or a close once answered);
- refuses a request line over ``MOHE_MAX_HEADER_KB`` with 414, a header block with 431;
- answers every malformed request with a JSON 400;
- keeps each address's budgets (`app.server.budget`): an address whose refused requests
  (any 4xx) outran ``MOHE_REFUSAL_RATE``, or whose camera management writes outran
  ``MOHE_MANAGE_RATE``, gets 429 (``Retry-After``, ``Connection: close``) from the request
  line and headers alone, its body never read and no route run.

``JsonWebSocketProtocol`` turns every non-101 handshake answer (websockets' own 400/414/431,
uvicorn's 403 and 500) into the JSON error body, and leaves the app's JSON denials alone;
its ``TextMessageGate`` closes a stream (1009) at the frame header of a text message over
``MOHE_STREAM_MAX_TEXT_KB``, before the parser buffers its payload. Both count in the
address's refusal budget.

``QuerylessLog`` strips the query string (and escapes control characters) from uvicorn's
"WebSocket /path" log lines, so nothing a client puts in the URL reaches the log verbatim.
"""

from __future__ import annotations

import asyncio
import logging
import resource
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from http import HTTPStatus
from typing import Any, ClassVar
from urllib.parse import unquote

import h11
import uvicorn
from fastapi import FastAPI
from uvicorn.protocols.http.h11_impl import H11Protocol
from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol
from websockets.datastructures import Headers
from websockets.http11 import Response
from websockets.protocol import State

from app.api.access_log import printable
from app.api.guard import error_json
from app.core.config import Settings
from app.server.budget import (
    WRITE_TOKEN_S,
    AddressBudget,
    ForwardedClient,
    TrustedProxies,
    retry_after_header,
)

_CODES = {
    400: "bad_request", 403: "forbidden", 404: "not_found", 408: "request_timeout",
    414: "uri_too_long", 426: "upgrade_required", 429: "too_many_requests",
    431: "header_too_large", 500: "internal_error", 503: "service_unavailable",
}


def error_code(status: int) -> str:
    """The stable error code for an HTTP status the server itself answers."""
    return _CODES.get(status, "http_error")


def raw_response(status: int, code: str, detail: str, extra: bytes = b"") -> bytes:
    """A complete HTTP/1.1 response with the JSON error body, closing the connection."""
    body = error_json(code, detail)
    phrase = HTTPStatus(status).phrase
    return (
        f"HTTP/1.1 {status} {phrase}\r\ncontent-type: application/json\r\n"
        f"content-length: {len(body)}\r\nconnection: close\r\n"
    ).encode("ascii") + extra + b"\r\n" + body


@dataclass(frozen=True)
class ServerLimits:
    """The connection-level limits; ``refused(limit)`` counts each refusal (a metric)."""

    max_connections: int
    max_connections_per_client: int
    header_timeout_s: float
    body_timeout_s: float
    max_header_bytes: int
    refused: Callable[[str], None]
    #: Refused requests per address (MOHE_REFUSAL_RATE), and management writes
    #: (MOHE_MANAGE_RATE); off by default here, `from_settings` sets them.
    refusals: AddressBudget = field(default_factory=lambda: _budget("REFUSAL"))
    changes: AddressBudget = field(default_factory=lambda: _budget("MANAGE"))
    #: Open HTTP connections by client address (WebSockets are counted as streams instead).
    open_by_client: Counter[str] = field(default_factory=Counter)
    #: Reverse proxies whose X-Forwarded-For names the address the budgets count.
    proxies: TrustedProxies = field(default_factory=TrustedProxies)

    @classmethod
    def from_settings(cls, settings: Settings, refused: Callable[[str], None]) -> ServerLimits:
        return cls(
            max_connections=settings.max_connections,
            max_connections_per_client=settings.max_connections_per_client,
            header_timeout_s=settings.header_timeout_s,
            body_timeout_s=settings.body_timeout_s,
            max_header_bytes=settings.max_header_kb * 1024,
            refused=refused,
            refusals=_budget("REFUSAL", settings.refusal_rate, settings.refusal_burst),
            changes=_budget("MANAGE", settings.manage_rate, settings.manage_burst),
            proxies=TrustedProxies(settings.trusted_proxies),
        )


def _budget(name: str, rate: float = 0.0, burst: int = 1) -> AddressBudget:
    """The per-address budget of MOHE_{name}_RATE and MOHE_{name}_BURST (0: no limit)."""
    return AddressBudget(rate, burst, setting=f"MOHE_{name}_RATE",
                         burst_setting=f"MOHE_{name}_BURST")


#: Methods of a camera management write (under /cameras), counted in MOHE_MANAGE_RATE.
WRITE_METHODS = frozenset({b"POST", b"PUT", b"PATCH", b"DELETE"})
#: How long, and how many bytes, a connection answered 429 is read (and dropped) before it
#: is closed: closing with the client's body unread would reset the connection and lose
#: the answer on its way.
LINGER_S = 1.0
LINGER_BYTES = 256 * 1024


def is_management_write(method: bytes, target: bytes) -> bool:
    """True for POST/PUT/PATCH/DELETE of ``/cameras`` or below (the path as routed)."""
    if method not in WRITE_METHODS:
        return False
    try:
        path = unquote(target.partition(b"?")[0].decode("ascii"))
    except UnicodeDecodeError:
        return False
    return path == "/cameras" or path.startswith("/cameras/")


class GuardedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with connection, time and size limits and JSON errors."""

    limits: ClassVar[ServerLimits]

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._header_timer: asyncio.TimerHandle | None = None
        self._body_timer: asyncio.TimerHandle | None = None
        self._upgraded = False
        self._address: str | None = None
        #: The address the current request's budgets count: the peer, or the client a
        #: trusted proxy forwarded it for (set from its head).
        self._spender: str | None = None
        self._head_bytes = 0  # bytes of the current request's head seen so far
        self._tail = b""  # its last 3 bytes: a CRLFCRLF may straddle two reads
        self._line_end = -1  # where its request line ends, once seen
        self._linger: int | None = None  # bytes still read and dropped after a 429, if any
        self._linger_timer: asyncio.TimerHandle | None = None
        self._write_started: float | None = None  # when a management write began, if one
        self._watch_conn()

    def _watch_conn(self) -> None:
        """Look at each request's head as h11 parses it (the budgets) and at each answer's
        status (a 4xx is a refusal)."""
        conn = self.conn
        parse, emit = conn.next_event, conn.send

        def next_event() -> Any:
            event = parse()
            if isinstance(event, h11.Request) and self._over_budget(event):
                return h11.NEED_DATA  # answered: nothing more of this connection is parsed
            return event

        def send(event: Any) -> bytes | None:
            if isinstance(event, h11.Response):
                if 400 <= event.status_code < 500:
                    self._count_refusal()
                self._charge_write()
                if event.status_code >= 200:
                    self._spender = None  # the next request on the connection says its own
            sent: bytes | None = emit(event)
            return sent

        conn.next_event = next_event  # type: ignore[method-assign]
        conn.send = send  # type: ignore[method-assign, assignment]

    def _count_refusal(self) -> None:
        spender = self._spender or self._address
        if spender is not None:
            self.limits.refusals.spend(spender)

    def _charge_write(self) -> None:
        """A management write being answered: one more of its address's changes for every
        WRITE_TOKEN_S it took."""
        started, self._write_started = self._write_started, None
        spender = self._spender or self._address
        if started is not None and spender is not None:
            took = self.loop.time() - started
            if took >= WRITE_TOKEN_S:
                self.limits.changes.spend(spender, float(int(took / WRITE_TOKEN_S)))

    def _over_budget(self, event: h11.Request) -> bool:
        """Refuse (429) a request of an address over one of its budgets; True if refused.
        A management write spends one of the address's changes."""
        if self._address is None:
            return False
        address = self.limits.proxies.client_of(self._address, (
            value.decode("latin-1") for name, value in event.headers
            if name == b"x-forwarded-for"))
        self._spender = address
        wait = self.limits.refusals.retry_after(address)
        if wait is not None:
            self._throttle_refusals(address, wait)
            return True
        if is_management_write(event.method, event.target):
            changes = self.limits.changes
            wait = changes.take(address)
            if wait is not None:
                self._throttle("manage_rate", wait, f"too many camera changes from "
                               f"{address}: the most one address may make is "
                               f"{changes.describe()}, a change counting once more per "
                               f"{WRITE_TOKEN_S:g} s it takes")
                return True
            self._write_started = self.loop.time()
        return False

    def _throttle_refusals(self, address: str, wait_s: float) -> None:
        self._throttle("refusal_rate", wait_s, f"too many refused requests from {address}: "
                       f"the most one address may have is {self.limits.refusals.describe()}")

    def _throttle(self, limit: str, wait_s: float, detail: str) -> None:
        """Answer 429 with Retry-After and close, reading (and dropping) what the client
        still sends for a moment so that the answer is not lost to a reset."""
        self.limits.refused(limit)
        self._cancel_timers()
        transport = self.transport
        if transport.is_closing():
            return
        seconds = retry_after_header(wait_s)
        transport.write(raw_response(
            429, "too_many_requests", f"{detail}; retry in {seconds} s",
            extra=f"retry-after: {seconds}\r\n".encode("ascii"),
        ))
        self._linger = LINGER_BYTES
        if transport.can_write_eof():
            transport.write_eof()
        self._linger_timer = self.loop.call_later(LINGER_S, transport.close)
        transport.resume_reading()

    def _refuse(self, status: int, limit: str, detail: str) -> None:
        self.limits.refused(limit)
        self._cancel_timers()
        if 400 <= status < 500:
            self._count_refusal()
        if not self.transport.is_closing():
            self.transport.write(raw_response(status, error_code(status), detail))
            self.transport.close()

    def _cancel_timers(self) -> None:
        for timer in (self._header_timer, self._body_timer):
            if timer is not None:
                timer.cancel()
        self._header_timer = self._body_timer = None

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        address = self.client[0] if self.client else "unknown"
        self._address = address
        self.limits.open_by_client[address] += 1
        if len(self.connections) > self.limits.max_connections:
            self._refuse(503, "connections", f"{self.limits.max_connections} connections are "
                         "open, the most this server takes (MOHE_MAX_CONNECTIONS); retry later")
            return
        if self.limits.open_by_client[address] > self.limits.max_connections_per_client:
            self._refuse(429, "connections_per_client", f"{address} holds "
                         f"{self.limits.max_connections_per_client} connections, the most one "
                         "address may (MOHE_MAX_CONNECTIONS_PER_CLIENT)")
            return
        wait = (None if self.limits.proxies.trusts(address)  # its clients: per request
                else self.limits.refusals.retry_after(address))
        if wait is not None:  # refused at once: not even its request line is read
            self._throttle_refusals(address, wait)
            return
        self._arm_header_timer()

    def _forget_address(self) -> None:
        if self._address is not None:
            open_ = self.limits.open_by_client
            open_[self._address] -= 1
            if open_[self._address] <= 0:
                del open_[self._address]
            self._address = None

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_timers()
        if self._linger_timer is not None:
            self._linger_timer.cancel()
            self._linger_timer = None
        self._forget_address()
        super().connection_lost(exc)

    def _arm_header_timer(self) -> None:
        if self._header_timer is None:
            self._header_timer = self.loop.call_later(
                self.limits.header_timeout_s, self._headers_too_slow
            )

    def _headers_too_slow(self) -> None:
        self._header_timer = None
        if self.conn.their_state is h11.IDLE:
            self._refuse(408, "header_timeout", "the request line and headers did not arrive "
                         f"within {self.limits.header_timeout_s:g} s (MOHE_HEADER_TIMEOUT_S)")

    def _body_too_slow(self) -> None:
        self._body_timer = None
        if self.conn.their_state is not h11.SEND_BODY:
            return
        cycle = self.cycle
        if cycle is not None and cycle.response_started:
            self.limits.refused("body_timeout")
            self.transport.close()  # answered already: stop reading a body nobody needs
            return
        if cycle is not None:
            cycle.disconnected = True  # the app's receive() now says http.disconnect
            cycle.message_event.set()
        self._refuse(408, "body_timeout", "the request body did not arrive within "
                     f"{self.limits.body_timeout_s:g} s of its headers (MOHE_BODY_TIMEOUT_S)")

    def data_received(self, data: bytes) -> None:
        if self._linger is not None:  # answered 429: dropped, closed once enough came
            self._linger -= len(data)
            if self._linger <= 0:
                self.transport.close()
            return
        if self.conn.their_state is h11.IDLE:
            self._arm_header_timer()
            if self._head_too_large(data):
                return
        super().data_received(data)
        self._track_state()

    def _head_too_large(self, data: bytes) -> bool:
        """Count the request line and headers as they arrive (h11 bounds only a block it
        has not yet parsed, so a whole oversized request in one read would pass); refuse
        with 414 or 431 past MOHE_MAX_HEADER_KB. True when refused."""
        limit = self.limits.max_header_bytes
        seen = self._tail + data
        end = seen.find(b"\r\n\r\n")
        head = self._head_bytes - len(self._tail) + (end + 4 if end >= 0 else len(seen))
        if self._line_end < 0 and (newline := seen.find(b"\n")) >= 0:
            self._line_end = self._head_bytes - len(self._tail) + newline
        if end >= 0:
            self._head_bytes, self._tail = 0, b""  # this request's head is complete
        else:
            self._head_bytes += len(data)
            self._tail = seen[-3:]
        if head <= limit:
            if end >= 0:
                self._line_end = -1
            return False
        kb = limit // 1024
        if self._line_end < 0 or self._line_end > limit:
            self._refuse(414, "header_size", f"the request line is over {kb} KB "
                         "(MOHE_MAX_HEADER_KB)")
        else:
            self._refuse(431, "header_size", f"the request headers are over {kb} KB "
                         "(MOHE_MAX_HEADER_KB)")
        return True

    def _track_state(self) -> None:
        """Disarm the header timer once headers are in; time the body until it is."""
        state = self.conn.their_state
        if self._upgraded or self._linger is not None or state is h11.IDLE \
                or self.transport.is_closing():
            return
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None
        if state is h11.SEND_BODY and self._body_timer is None:
            self._body_timer = self.loop.call_later(
                self.limits.body_timeout_s, self._body_too_slow
            )
        elif state is not h11.SEND_BODY and self._body_timer is not None:
            self._body_timer.cancel()
            self._body_timer = None

    def handle_websocket_upgrade(self, event: h11.Request) -> None:
        self._upgraded = True  # the WebSocket protocol owns the connection from here
        self._cancel_timers()
        self._forget_address()  # from here it counts as a stream (MOHE_MAX_STREAMS_*)
        super().handle_websocket_upgrade(event)

    def send_400_response(self, msg: str) -> None:
        self._refuse(400, "malformed_request", "malformed HTTP request (bad request line, "
                     "header or bytes in the path)")


def _json_handshake_response(response: Response) -> Response:
    """``response`` with the JSON error body unless it is a 101 or already JSON."""
    headers = response.headers
    if response.status_code < 400 or "json" in headers.get("Content-Type", ""):
        return response
    text = bytes(response.body).decode("utf-8", "replace").strip() or (
        "the WebSocket handshake was refused"
    )
    body = error_json(error_code(response.status_code), text)
    fresh = Headers([(k, v) for k, v in headers.raw_items()
                     if k.lower() not in ("content-type", "content-length")])
    fresh["Content-Type"] = "application/json"
    fresh["Content-Length"] = str(len(body))
    return Response(response.status_code, response.reason_phrase, fresh, body)


class TextMessageGate:
    """Follows a client's WebSocket frames header by header in the raw bytes, so that a text
    message announced longer than ``limit_bytes`` is refused from its frame header, before
    its payload is buffered.

    Why: the websockets parser buffers a whole frame (up to ``ws_max_size``, sized for
    image frames) before the app sees it; two clients sending 19 MB text messages in a
    loop held 500 MiB that way (``python -m bench.abuse``, ws_text_flood). Fragmented text
    messages count their frames together; binary and control frames pass unlimited here.
    Feed it the bytes that follow the handshake request, in order.
    """

    def __init__(self, limit_bytes: int) -> None:
        self.limit_bytes = limit_bytes
        self._head = bytearray()  # the frame header read so far
        self._skip = 0  # payload bytes of the current frame still to pass
        self._text: int | None = None  # bytes so far of an unfinished text message

    def over_limit(self, data: bytes) -> int | None:
        """Feed the next bytes; the announced size of a text message over the limit, or
        None while every text message stays within it."""
        i, n = 0, len(data)
        while i < n:
            if self._skip:
                step = min(self._skip, n - i)
                self._skip -= step
                i += step
                continue
            self._head.append(data[i])
            i += 1
            size = _frame_header_size(self._head)
            if size is None or len(self._head) < size:
                continue
            opcode, fin, length = _parse_frame_header(self._head)
            self._head.clear()
            self._skip = length
            total = 0
            if opcode == 0x1:  # a text message starts
                total = length
                self._text = None if fin else length
            elif opcode == 0x0 and self._text is not None:  # it goes on
                total = self._text + length
                self._text = None if fin else total
            elif opcode == 0x2:
                self._text = None
            if total > self.limit_bytes:
                self._skip -= min(self._skip, n - i)  # the rest of this chunk is its payload
                return total
        return None

    def drain(self, data: bytes) -> bool:
        """After a refusal: let ``data`` pass unread towards the refused frame's end; True
        once all of its payload has arrived (closing the socket then sends no reset)."""
        self._skip -= min(self._skip, len(data))
        return self._skip == 0


def _frame_header_size(head: bytearray) -> int | None:
    """Bytes of a WebSocket frame header (RFC 6455 5.2) from its first two, else None."""
    if len(head) < 2:
        return None
    length = head[1] & 0x7F
    extended = 2 if length == 126 else 8 if length == 127 else 0
    return 2 + extended + (4 if head[1] & 0x80 else 0)


def _parse_frame_header(head: bytearray) -> tuple[int, bool, int]:
    """(opcode, FIN, payload length) of a complete frame header."""
    length = head[1] & 0x7F
    if length == 126:
        length = int.from_bytes(head[2:4], "big")
    elif length == 127:
        length = int.from_bytes(head[2:10], "big")
    return head[0] & 0x0F, bool(head[0] & 0x80), length


#: How long a stream refused for an oversized text message may go on sending it, s.
REFUSED_DRAIN_S = 5.0
#: How much more of it is read before the connection is cut all the same: enough for a
#: client that overshot the limit to get its close frame, not a 19 MB copy per flooder.
REFUSED_DRAIN_BYTES = 1 << 20


class JsonWebSocketProtocol(WebSocketsSansIOProtocol):
    """uvicorn's websockets protocol whose own handshake errors are JSON, and which closes a
    stream (1009) at the header of a text message over ``text_limit_bytes``."""

    #: Set by ``uvicorn_config``: the largest text message, and the refusal counter.
    text_limit_bytes: ClassVar[int | None] = None
    refusal_counters: ClassVar[tuple[Callable[[str], None], ...]] = ()
    #: The addresses' refusal budget (MOHE_REFUSAL_RATE) its refusals are counted in, and
    #: the proxies whose X-Forwarded-For names the address.
    refusals: ClassVar[AddressBudget | None] = None
    proxies: ClassVar[TrustedProxies] = TrustedProxies()

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        plain_send = self.conn.send_response

        def send_json(response: Response) -> None:
            if 400 <= response.status_code < 500:
                self._count_refusal()
            plain_send(_json_handshake_response(response))

        self.conn.send_response = send_json  # type: ignore[method-assign]
        limit = self.text_limit_bytes
        self._gate = TextMessageGate(limit) if limit else None
        self._request_seen = False
        self._refused = False
        self._drained = 0  # bytes read and dropped since the refusal

    def _count_refusal(self) -> None:
        budget = self.refusals
        if budget is not None and self.client:
            request = getattr(self, "request", None)
            forwarded = request.headers.get_all("X-Forwarded-For") if request is not None \
                else ()
            budget.spend(self.proxies.client_of(self.client[0], forwarded))

    def data_received(self, data: bytes) -> None:
        if self._refused:
            assert self._gate is not None
            self._drained += len(data)
            if self._gate.drain(data) or self._drained > REFUSED_DRAIN_BYTES:
                self.transport.close()
            return
        # The first call carries the handshake request (uvicorn hands it over at the
        # upgrade); frames start with the next one.
        if self._gate is not None and self._request_seen:
            size = self._gate.over_limit(data)
            if size is not None:
                self._refuse_text(size)
                return
        self._request_seen = True
        super().data_received(data)

    def _refuse_text(self, size: int) -> None:
        """Close (1009) at once, then read the rest of the refused frame without keeping it:
        closing a socket with unread bytes would reset the connection and lose the close
        frame on its way to the client. A client still sending after REFUSED_DRAIN_S, or
        REFUSED_DRAIN_BYTES more, is cut off anyway."""
        assert self._gate is not None
        self._refused = True
        limit = self.text_limit_bytes
        for count in self.refusal_counters:
            count("stream_text_size")
        self._count_refusal()
        if self.conn.state is State.OPEN and not self.close_sent:
            reason = (f"text message of {size} bytes is over the {limit}-byte limit "
                      "(MOHE_STREAM_MAX_TEXT_KB)")
            self.conn.fail(1009, reason)
            self.transport.write(b"".join(self.conn.data_to_send()))
            self.queue.put_nowait({"type": "websocket.disconnect", "code": 1009,
                                   "reason": reason})
        self.close_sent = True
        if self._gate.drain(b""):
            self.transport.close()
        else:
            asyncio.get_running_loop().call_later(REFUSED_DRAIN_S, self.transport.close)

    def handle_handshake_exception(self) -> None:
        output = b"".join(self.conn.data_to_send())
        status = 400
        if output.startswith(b"HTTP/1.1 "):
            status = int(output[9:12])
        detail = {414: "the request line is too long", 431: "the request headers are too large"}
        response = raw_response(
            status, error_code(status), "failed to open a WebSocket connection: "
            + detail.get(status, "invalid handshake request"),
        )
        self.handshake_complete = True
        self.close_sent = True
        self.transport.write(response)
        self.transport.close()


class QuerylessLog(logging.Filter):
    """Drops the query string from uvicorn's ``"WebSocket <path>"`` lines and escapes them."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str) and '"WebSocket %s"' in record.msg:
            args = record.args
            if isinstance(args, tuple) and len(args) >= 2 and isinstance(args[1], str):
                path = printable(args[1].split("?", 1)[0])
                record.args = (args[0], path, *args[2:])
        return True


def install_log_filter() -> None:
    """Attach `QuerylessLog` to uvicorn's error logger, once."""
    logger = logging.getLogger("uvicorn.error")
    if not any(isinstance(f, QuerylessLog) for f in logger.filters):
        logger.addFilter(QuerylessLog())


def raise_file_limit() -> int:
    """Raise the soft open-files limit to the hard one (connections are files); the new soft
    limit, or the old one where it cannot be raised."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard != resource.RLIM_INFINITY and soft < hard:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
            return hard
        except (ValueError, OSError):
            return soft
    return soft


def refusal_counter(app: FastAPI) -> Callable[[str], None]:
    """Counts a server-level refusal in the app's mohe_limit_refusals_total (once started)."""

    def refused(limit: str) -> None:
        state = getattr(app.state, "mohe", None)
        if state is not None:
            state.metrics.limit_refusals.labels(limit).inc()

    return refused


def uvicorn_config(app: FastAPI, settings: Settings, **overrides: Any) -> uvicorn.Config:
    """The uvicorn Config `mohe serve` (and the live-server tests) run the app under."""
    limits = ServerLimits.from_settings(settings, refusal_counter(app))
    http = type("MoheH11Protocol", (GuardedH11Protocol,), {"limits": limits})
    ws = type("MoheWebSocketProtocol", (JsonWebSocketProtocol,), {
        "text_limit_bytes": int(settings.stream_max_text_kb * 1024),
        "refusal_counters": (refusal_counter(app),), "refusals": limits.refusals,
        "proxies": limits.proxies,
    })
    install_log_filter()
    options: dict[str, Any] = {
        "host": settings.host, "port": settings.port, "log_level": settings.log_level,
        "access_log": False, "lifespan": "on",
        "ws_max_size": int(settings.stream_max_message_mb * 1024 * 1024),
        # No permessage-deflate: JPEG frames do not compress, and a deflated text message
        # would announce its compressed size, slipping a 4 KB bomb past TextMessageGate.
        "ws_per_message_deflate": False,
        # Keepalive pings find a peer that is gone: /events consumers send nothing, so no
        # idle timeout applies to them (app.api.guard) and this is what ends a dead one.
        "ws_ping_interval": settings.ws_ping_interval_s,
        "ws_ping_timeout": settings.ws_ping_timeout_s,
        "http": http, "ws": ws,
        "h11_max_incomplete_event_size": limits.max_header_bytes,
        # The client behind a proxy is MOHE_TRUSTED_PROXIES' to name (ForwardedClient), not
        # uvicorn's: its default believes X-Forwarded-For from any loopback peer.
        "proxy_headers": False,
        **overrides,
    }
    return uvicorn.Config(ForwardedClient(app, limits.proxies), **options)

"""WebSocket authentication for browsers: short-lived, single-use tickets.

A browser cannot set headers on a WebSocket, and a key in the URL ends up in access logs,
proxies and the history. So the web UI first ``POST /ws-ticket`` with its API key (a normal
authenticated request) and opens the socket offering two subprotocols::

    new WebSocket(url, ["mohe", "mohe.ticket." + ticket])

The server redeems the ticket (once; it expires after ``TICKET_TTL_S``) and accepts with the
``mohe`` subprotocol, which a browser requires to be echoed. Clients that can set headers
(the Python client) keep sending ``X-API-Key`` or ``Authorization: Bearer``.
"""

from __future__ import annotations

import secrets
import time
from collections import OrderedDict
from collections.abc import Callable

from starlette.requests import HTTPConnection

from app.api.deps import Unauthorized, check_api_key

#: The subprotocol the server accepts with; a ticket rides in a second one.
SUBPROTOCOL = "mohe"
TICKET_PREFIX = "mohe.ticket."
TICKET_TTL_S = 30.0
#: Tickets outstanding at once; past that the oldest are forgotten (a client that asks for
#: tickets in a loop cannot grow the server's memory).
MAX_OUTSTANDING = 1024


class TicketBook:
    """Issued tickets and their expiry (monotonic seconds); each can be redeemed once.

    ``clock`` is injectable so expiry can be tested without sleeping.
    """

    def __init__(
        self, ttl_s: float = TICKET_TTL_S, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.ttl_s = ttl_s
        self._clock = clock
        self._expiry: OrderedDict[str, float] = OrderedDict()

    def __len__(self) -> int:
        return len(self._expiry)

    def issue(self) -> str:
        """A new ticket: 32 url-safe random characters (valid in a subprotocol token)."""
        now = self._clock()
        while self._expiry and next(iter(self._expiry.values())) <= now:
            self._expiry.popitem(last=False)
        while len(self._expiry) >= MAX_OUTSTANDING:
            self._expiry.popitem(last=False)
        ticket = secrets.token_urlsafe(24)
        self._expiry[ticket] = now + self.ttl_s
        return ticket

    def redeem(self, ticket: str) -> bool:
        """True once for a ticket that was issued and has not expired; False after."""
        expiry = self._expiry.pop(ticket, None)
        return expiry is not None and self._clock() < expiry


def offered_protocols(conn: HTTPConnection) -> list[str]:
    """The subprotocols the client offered (``Sec-WebSocket-Protocol``), in order."""
    header = conn.headers.get("sec-websocket-protocol", "")
    return [p.strip() for p in header.split(",") if p.strip()]


def accepted_subprotocol(conn: HTTPConnection) -> str | None:
    """``mohe`` when the client offered it (a browser fails the handshake otherwise)."""
    return SUBPROTOCOL if SUBPROTOCOL in offered_protocols(conn) else None


def check_websocket_auth(conn: HTTPConnection, expected: str | None, book: TicketBook) -> None:
    """Raise 401 unless the socket carries a valid ticket subprotocol or the API key header.

    No key configured: open, as for HTTP. A ticket that is offered but unknown, expired or
    already used is refused even if a header key is present too: the client asked to be
    judged by the ticket.
    """
    if expected is None:
        return
    offered = offered_protocols(conn)
    tickets = [p.removeprefix(TICKET_PREFIX) for p in offered if p.startswith(TICKET_PREFIX)]
    if tickets:
        if not book.redeem(tickets[0]):
            raise Unauthorized(
                "WebSocket ticket unknown, expired or already used; POST /ws-ticket for a new one"
            )
        return
    check_api_key(conn, expected)


def tickets_of(conn: HTTPConnection) -> TicketBook:
    """The app's ticket book (made by create_app)."""
    book: TicketBook = conn.app.state.tickets
    return book

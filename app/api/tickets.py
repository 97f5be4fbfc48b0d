"""WebSocket authentication for browsers: short-lived, single-use tickets.

A browser cannot set headers on a WebSocket, and a key in the URL ends up in access logs,
proxies and the history. So the web UI first ``POST /ws-ticket`` with its API key (a normal
authenticated request) and opens the socket offering two subprotocols::

    new WebSocket(url, ["mohe", "mohe.ticket." + ticket])

The server redeems the ticket (once; it expires after ``TICKET_TTL_S``) and accepts with the
``mohe`` subprotocol, which a browser requires to be echoed. Clients that can set headers
(the Python client) keep sending ``X-API-Key`` or ``Authorization: Bearer``.

One process keeps its tickets in memory (`TicketBook`). A fleet replica keeps them in Redis
(`app.fleet.tickets`, wired by `app.api.fleet`), so a ticket issued by one replica is
redeemed once on any; while Redis cannot be reached, issuing and redeeming answer 503
``ticket_store_unavailable`` within a couple of seconds instead of hanging.
"""

from __future__ import annotations

import secrets
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import Protocol

from starlette.requests import HTTPConnection

from app.api.deps import Unauthorized, check_api_key
from app.core.errors import MoheError
from app.fleet.tickets import ANY_ROUTE as ANY_ROUTE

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


class TicketStoreUnavailable(MoheError):
    """The shared ticket store (Redis, in a fleet) cannot be reached (503)."""

    status = 503
    code = "ticket_store_unavailable"


class Tickets(Protocol):
    """Where tickets are issued and redeemed: this process, or the fleet's Redis."""

    @property
    def ttl_s(self) -> float: ...

    async def issue(self, route: str) -> str:
        """A new ticket for ``route`` (`ANY_ROUTE`: every WebSocket route)."""
        ...

    async def redeem(self, token: str, route: str) -> bool:
        """True once for a live ticket of ``route``; raises `TicketStoreUnavailable`."""
        ...


class LocalTickets:
    """One process's `TicketBook` behind the `Tickets` interface (every ticket is good for
    every WebSocket route)."""

    def __init__(self, book: TicketBook) -> None:
        self.book = book

    @property
    def ttl_s(self) -> float:
        return self.book.ttl_s

    async def issue(self, route: str) -> str:
        return self.book.issue()

    async def redeem(self, token: str, route: str) -> bool:
        return self.book.redeem(token)


def offered_protocols(conn: HTTPConnection) -> list[str]:
    """The subprotocols the client offered (``Sec-WebSocket-Protocol``), in order."""
    header = conn.headers.get("sec-websocket-protocol", "")
    return [p.strip() for p in header.split(",") if p.strip()]


def accepted_subprotocol(conn: HTTPConnection) -> str | None:
    """``mohe`` when the client offered it (a browser fails the handshake otherwise)."""
    return SUBPROTOCOL if SUBPROTOCOL in offered_protocols(conn) else None


async def check_websocket_auth(
    conn: HTTPConnection, expected: str | None, book: Tickets
) -> None:
    """Raise 401 unless the socket carries a valid ticket subprotocol or the API key header.

    No key configured: open, as for HTTP. A ticket that is offered but unknown, expired or
    already used is refused even if a header key is present too: the client asked to be
    judged by the ticket. A ticket store that cannot be reached: 503
    (`TicketStoreUnavailable`).
    """
    if expected is None:
        return
    offered = offered_protocols(conn)
    tickets = [p.removeprefix(TICKET_PREFIX) for p in offered if p.startswith(TICKET_PREFIX)]
    if tickets:
        if not await book.redeem(tickets[0], conn.scope.get("path", "")):
            raise Unauthorized(
                "WebSocket ticket unknown, expired or already used; POST /ws-ticket for a new one"
            )
        return
    check_api_key(conn, expected)


def tickets_of(conn: HTTPConnection) -> Tickets:
    """The app's tickets: the fleet's shared ones in fleet mode, else the process's book
    (made by create_app)."""
    fleet = getattr(conn.app.state, "fleet", None)
    if fleet is not None:
        shared: Tickets = fleet.tickets
        return shared
    return LocalTickets(conn.app.state.tickets)


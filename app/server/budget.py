"""What one client address may spend, counted per address in token buckets.

Two budgets, both enforced by the server's protocol (`app.server.protocols`) from the
request line and headers alone, so a client over one is answered 429 (``Retry-After``,
``Connection: close``, the JSON error body naming the setting) before its body is read and
before any route runs:

- **refusals** (``MOHE_REFUSAL_RATE`` per second, ``MOHE_REFUSAL_BURST``): requests the
  service refused (any 4xx answer: a wrong key, an oversized or malformed request, a
  frame over a limit, a refused WebSocket handshake or text message). An address whose
  refusals outrun its budget gets every request refused at once until a refusal is in its
  budget again: a closed loop of bad requests costs the service a 429, not a parse.
- **changes** (``MOHE_MANAGE_RATE`` per second, ``MOHE_MANAGE_BURST``): camera management
  writes (POST, PUT, PATCH, DELETE under ``/cameras``): each writes files, may load a
  detector session, and waits its turn with every other write. A write counts once when
  it starts and once more for every ``WRITE_TOKEN_S`` it took until its answer, so a flood
  of writes that each load a session runs out of its budget as soon as one of cheap ones.

A rate of 0 turns a budget off. Loopback and private addresses are counted like any other:
a service reachable from a building's network has neighbours it cannot vouch for. Behind a
reverse proxy (the fleet's nginx) every request comes from the proxy's address: with the
proxy listed in ``MOHE_TRUSTED_PROXIES`` a request counts against the client its
``X-Forwarded-For`` names (`TrustedProxies`), so one careless client does not spend
everyone's budget.

The same resolution names the client to the app (`ForwardedClient`, the ASGI layer
`mohe serve` puts around it): the frame admission's fair turns, the per-address stream
limits and the request log see the client a trusted proxy forwarded for, never an address
an untrusted peer wrote in a header.
"""

from __future__ import annotations

import ipaddress
import math
import time
from collections.abc import Callable, Iterable, Sequence

from starlette.types import ASGIApp, Receive, Scope, Send

#: A camera management write counts one more for every this many seconds it took.
WRITE_TOKEN_S = 0.1


class AddressBudget:
    """Per client address, ``burst`` tokens refilled at ``rate`` per second (0: no limit).

    ``setting``: the environment variable of the rate, named in refusals. At most
    ``max_addresses`` addresses are remembered: past that, full buckets (which remember
    nothing) are forgotten first, then the oldest.
    """

    def __init__(
        self, rate: float, burst: int, *, setting: str, burst_setting: str,
        clock: Callable[[], float] = time.monotonic, max_addresses: int = 65_536,
    ) -> None:
        self.rate = rate
        self.burst = max(1, burst)
        self.setting = setting
        self.burst_setting = burst_setting
        self.clock = clock
        self.max_addresses = max_addresses
        #: address → (tokens, when they were counted)
        self._buckets: dict[str, tuple[float, float]] = {}

    @property
    def enabled(self) -> bool:
        return self.rate > 0

    def tokens(self, address: str) -> float:
        """The tokens ``address`` has now (``burst`` for an address not seen)."""
        bucket = self._buckets.get(address)
        if bucket is None:
            return float(self.burst)
        tokens, stamp = bucket
        return min(float(self.burst), tokens + (self.clock() - stamp) * self.rate)

    def retry_after(self, address: str) -> float | None:
        """Seconds until ``address`` has a token again; None when it has one now."""
        if not self.enabled:
            return None
        tokens = self.tokens(address)
        return None if tokens >= 1.0 else (1.0 - tokens) / self.rate

    def spend(self, address: str, tokens: float = 1.0) -> None:
        """Take ``tokens`` from ``address`` (never below zero)."""
        if not self.enabled:
            return
        left = max(0.0, self.tokens(address) - tokens)
        self._buckets.pop(address, None)  # re-inserted last: the dict's order is recency
        self._buckets[address] = (left, self.clock())
        if len(self._buckets) > self.max_addresses:
            self._forget()

    def take(self, address: str) -> float | None:
        """One token of ``address`` if it has one (None), else the seconds to wait."""
        wait = self.retry_after(address)
        if wait is None:
            self.spend(address)
        return wait

    def _forget(self) -> None:
        full = [a for a in self._buckets if self.tokens(a) >= self.burst]
        for address in full:
            del self._buckets[address]
        while len(self._buckets) > self.max_addresses:
            del self._buckets[next(iter(self._buckets))]

    def describe(self) -> str:
        """The limit in words, for a refusal: ``10/s, burst 50 (MOHE_…)``."""
        return (f"{self.rate:g} per second, burst {self.burst} ({self.setting}, "
                f"{self.burst_setting})")


def retry_after_header(seconds: float) -> int:
    """The whole seconds a ``Retry-After`` header says (at least 1)."""
    return max(1, math.ceil(seconds))


class TrustedProxies:
    """The reverse proxies (addresses or CIDR networks) whose ``X-Forwarded-For`` is
    believed: a request through one counts against the address the proxies forwarded it
    for, the right-most entry of the header that is not itself a trusted proxy (entries to
    its left are the client's to write, so they are never used)."""

    def __init__(self, networks: Sequence[str] = ()) -> None:
        self.networks = tuple(ipaddress.ip_network(n, strict=False) for n in networks)

    def trusts(self, address: str) -> bool:
        """Whether ``address`` is one of the proxies."""
        if not self.networks:
            return False
        try:
            ip = ipaddress.ip_address(address)
        except ValueError:
            return False
        return any(ip in net for net in self.networks)

    def client_of(self, peer: str, forwarded: Iterable[str]) -> str:
        """The address a request from ``peer`` counts against, given the values of its
        ``X-Forwarded-For`` headers: ``peer`` unless it is a trusted proxy."""
        if not self.trusts(peer):
            return peer
        hops = [hop.strip() for value in forwarded for hop in value.split(",") if hop.strip()]
        for hop in reversed(hops):
            if not self.trusts(hop):
                return hop[:64]
        return peer


class ForwardedClient:
    """ASGI layer: a request (or WebSocket) from a trusted proxy has the client its
    ``X-Forwarded-For`` names as ``scope["client"]`` (and the proxy's ``X-Forwarded-Proto``
    as its scheme); every other request keeps its peer. `TrustedProxies.client_of` is the
    one resolution, shared with the budgets; with no proxy listed nothing changes, whatever
    the headers say."""

    def __init__(self, app: ASGIApp, proxies: TrustedProxies) -> None:
        self.app = app
        self.proxies = proxies

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        peer = scope.get("client")
        if scope["type"] in ("http", "websocket") and peer and self.proxies.trusts(peer[0]):
            headers: list[tuple[bytes, bytes]] = scope.get("headers", [])
            forwarded = [v.decode("latin-1") for k, v in headers if k == b"x-forwarded-for"]
            client = self.proxies.client_of(peer[0], forwarded)
            scope = {**scope, "client": (client, 0) if client != peer[0] else peer}
            proto = [v.decode("latin-1") for k, v in headers if k == b"x-forwarded-proto"]
            scheme = proto[-1].split(",")[-1].strip().lower() if proto else ""
            if scheme in ("http", "https"):
                ws = scope["type"] == "websocket"
                scope["scheme"] = {"http": "ws", "https": "wss"}[scheme] if ws else scheme
        await self.app(scope, receive, send)

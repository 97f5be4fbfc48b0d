"""Single-use WebSocket tickets shared by the fleet: issued on one replica, redeemed once on
any (``GETDEL``), for the one route they were issued for (or for any, `ANY_ROUTE`), before
they expire."""

from __future__ import annotations

import secrets

import redis.asyncio as aioredis

from app.fleet.client import DEFAULT_PREFIX

#: The route of a ticket good for every WebSocket route of the service.
ANY_ROUTE = "*"
_TOKEN_CHARS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789-_")


class TicketBook:
    """Tickets in Redis under ``PREFIX:ticket:TOKEN`` → route, with an expiry."""

    def __init__(
        self, client: aioredis.Redis, *, ttl_s: float = 30.0, prefix: str = DEFAULT_PREFIX
    ) -> None:
        if ttl_s <= 0:
            raise ValueError(f"ticket TTL must be positive, got {ttl_s}")
        self.client = client
        self.ttl_s = ttl_s
        self.prefix = prefix

    def _key(self, token: str) -> str:
        return f"{self.prefix}:ticket:{token}"

    async def issue(self, route: str) -> str:
        """A new ticket for ``route`` (e.g. ``/stream``, or `ANY_ROUTE`)."""
        token = secrets.token_urlsafe(24)
        await self.client.set(self._key(token), route, px=max(1, int(self.ttl_s * 1000)))
        return token

    async def redeem(self, token: str, route: str) -> bool:
        """True once for a live ticket of ``route``; the ticket is spent whatever the answer,
        so a ticket shown on the wrong route cannot be tried again elsewhere."""
        if not token or len(token) > 64 or not set(token) <= _TOKEN_CHARS:
            return False
        issued_for = await self.client.getdel(self._key(token))
        return issued_for is not None and str(issued_for) in (route, ANY_ROUTE)

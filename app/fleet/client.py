"""The Redis connection the fleet modules share, and the errors that mean "Redis is away"."""

from __future__ import annotations

import asyncio
import os
import secrets
import socket
from typing import Any

import redis.asyncio as aioredis
from redis.exceptions import ConnectionError as RedisConnectionError
from redis.exceptions import TimeoutError as RedisTimeoutError

#: What a call raises while Redis cannot be reached (a restart, a partition, a full server).
REDIS_DOWN: tuple[type[BaseException], ...] = (
    RedisConnectionError,
    RedisTimeoutError,
    ConnectionError,
    TimeoutError,
    OSError,
)

def reraise_if_cancelled() -> None:
    """Call in an ``except REDIS_DOWN`` of a retry loop: a cancellation that the client
    reported as a timeout (its socket timeout and the cancel raced) still ends the loop."""
    task = asyncio.current_task()
    if task is not None and task.cancelling():
        raise asyncio.CancelledError


#: Every key the fleet writes starts with this (``mohe:lease:cam1``, ``mohe:profiles``...).
DEFAULT_PREFIX = "mohe"


def connect(url: str, *, timeout_s: float = 2.0) -> aioredis.Redis:
    """An asyncio client for ``url`` with short socket timeouts, so a missing Redis shows as
    an error within ``timeout_s`` instead of hanging a lease renewal. Replies are text."""
    return aioredis.Redis.from_url(
        url,
        decode_responses=True,
        socket_timeout=timeout_s,
        socket_connect_timeout=timeout_s,
        health_check_interval=0,
        retry_on_timeout=False,
    )


def default_replica_id() -> str:
    """The hostname (a pod's name on Kubernetes) plus a nonce of this boot, so a process that
    restarts under the same name is a new member and never mistakes its old leases for its own."""
    host = socket.gethostname() or "mohe"
    clean = "".join(c if c.isalnum() or c in "-_." else "-" for c in host)[:96]
    return f"{clean}-{os.getpid():x}{secrets.token_hex(3)}"


def stream_entries(reply: Any) -> list[tuple[str, dict[str, str]]]:
    """``(entry id, fields)`` of every entry in an XREAD reply (the RESP2 list that
    :func:`app.fleet.client.connect` gets; a mapping of stream → entries also reads)."""
    out: list[tuple[str, dict[str, str]]] = []
    streams = reply.items() if isinstance(reply, dict) else (reply or [])
    for item in streams:
        for entry_id, fields in item[1]:
            out.append((str(entry_id), {str(k): str(v) for k, v in dict(fields).items()}))
    return out

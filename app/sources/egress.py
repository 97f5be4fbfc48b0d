"""Every HTTP(S) connection a decoder makes goes through one local proxy that checks where
it goes.

The decoder (FFmpeg, under OpenCV or PyAV) opens more than the URL it is given: an HLS
playlist's variants, segments and keys, each of which may be redirected, and a live
playlist names new segments every few seconds. None of that can be checked before the
open, so the service points FFmpeg's ``http_proxy`` option (which HLS passes on to every
nested open) at `EgressProxy`, a forward proxy on 127.0.0.1 that connects only where a
source being opened or read may go (`SourcePolicy.follows`: its own host, or
MOHE_SOURCE_HOSTS) and answers 403 otherwise, before any connection is made.

Each open holds a `Lease` for its source's host while it is open; the lease also says at
which address each host is reached (the one the open checked, `app.sources.policy.Pins`),
so that a name re-pointed after the check (DNS rebinding) is never followed. The proxy is one per
process, started by the first open that needs it, with one thread to accept and one per
open connection (a connection's thread ends with it).
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import socket
import threading
from collections.abc import Callable
from urllib.parse import urlsplit

from app.core.redact import mask_url

log = logging.getLogger("mohe.sources")

#: Decides whether a connection to ``scheme://host:port/`` may be made.
Allows = Callable[[str], bool]
#: The address to connect to for (host, port); raises when there is none allowed.
Address = Callable[[str, int], str]
_MAX_HEAD = 16 * 1024
_IO_TIMEOUT_S = 30.0
_HOP_HEADERS = ("proxy-connection", "connection", "proxy-authorization", "keep-alive")


class Lease:
    """One open source's permission: the proxy lets through what ``allows`` accepts until
    `release`."""

    def __init__(self, proxy: EgressProxy, allows: Allows, address: Address | None) -> None:
        self.proxy = proxy
        self.allows = allows
        self.address = address

    def release(self) -> None:
        self.proxy._drop(self)


class EgressProxy:
    """A forward proxy on 127.0.0.1 (``url``) for plain requests and CONNECT tunnels."""

    def __init__(self) -> None:
        self._leases: list[Lease] = []
        self._lock = threading.Lock()
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = self._listener.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        #: Connections refused, and connections made, since the proxy started.
        self.refused = 0
        self.forwarded = 0
        self._thread = threading.Thread(target=self._accept, name="mohe-egress", daemon=True)
        self._thread.start()

    def lease(self, allows: Allows, address: Address | None = None) -> Lease:
        """Let through what ``allows`` accepts, to the address ``address`` gives (None:
        the host name as the system resolves it), until the lease is released."""
        lease = Lease(self, allows, address)
        with self._lock:
            self._leases.append(lease)
        return lease

    def _drop(self, lease: Lease) -> None:
        with self._lock, contextlib.suppress(ValueError):
            self._leases.remove(lease)

    def allows(self, url: str) -> bool:
        return self._lease_for(url) is not None

    def _lease_for(self, url: str) -> Lease | None:
        with self._lock:
            leases = list(self._leases)
        return next((lease for lease in leases if lease.allows(url)), None)

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self._listener.accept()
            except OSError:
                return
            threading.Thread(target=self._serve, args=(client,), daemon=True,
                             name="mohe-egress-connection").start()

    def _serve(self, client: socket.socket) -> None:
        upstream: socket.socket | None = None
        try:
            client.settimeout(_IO_TIMEOUT_S)
            head, rest = _read_head(client)
            if head is None:
                return
            request = _parse(head)
            if request is None:
                client.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n")
                return
            url, host, port, forward = request
            lease = self._lease_for(url)
            address = None
            if lease is not None:
                try:
                    address = lease.address(host, port) if lease.address else host
                except Exception:  # resolves to no allowed address
                    address = None
            if address is None:
                self.refused += 1
                log.debug("egress refused: %s", mask_url(url))
                client.sendall(b"HTTP/1.1 403 Forbidden\r\nContent-Length: 0\r\n"
                               b"Connection: close\r\n\r\n")
                return
            try:
                upstream = socket.create_connection((address, port), timeout=_IO_TIMEOUT_S)
            except OSError:
                client.sendall(b"HTTP/1.1 502 Bad Gateway\r\nContent-Length: 0\r\n"
                               b"Connection: close\r\n\r\n")
                return
            self.forwarded += 1
            if forward is None:
                client.sendall(b"HTTP/1.1 200 Connection established\r\n\r\n")
            else:
                upstream.sendall(forward)
            if rest:
                upstream.sendall(rest)
            _splice(client, upstream)
        except OSError:
            pass
        finally:
            client.close()
            if upstream is not None:
                upstream.close()


def _read_head(client: socket.socket) -> tuple[bytes | None, bytes]:
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = client.recv(4096)
        if not chunk or len(data) > _MAX_HEAD:
            return None, b""
        data += chunk
    head, _, rest = data.partition(b"\r\n\r\n")
    return head, rest


def _parse(head: bytes) -> tuple[str, str, int, bytes | None] | None:
    """(the URL checked, host, port, the request to send on: None for a CONNECT tunnel)."""
    try:
        lines = head.decode("latin-1").split("\r\n")
        method, target, version = lines[0].split(" ")
    except ValueError:
        return None
    if method.upper() == "CONNECT":
        host, _, port = target.rpartition(":")
        host = host.strip("[]").lower()
        if not host or not port.isdigit():
            return None
        return f"https://{target.lower()}/", host, int(port), None
    parts = urlsplit(target)
    try:
        number = parts.port or 80
    except ValueError:
        return None
    if parts.scheme.lower() != "http" or not parts.hostname:
        return None
    path = (parts.path or "/") + (f"?{parts.query}" if parts.query else "")
    headers = [h for h in lines[1:] if h.split(":", 1)[0].strip().lower() not in _HOP_HEADERS]
    # One request per connection: the server closes after it, so does the proxy.
    forward = "\r\n".join([f"{method} {path} {version}", *headers, "Connection: close"])
    return target, parts.hostname.lower(), number, (forward + "\r\n\r\n").encode("latin-1")


def _splice(a: socket.socket, b: socket.socket) -> None:
    """Copy both ways until either side closes or is silent for the I/O timeout."""
    peers = {a: b, b: a}
    while True:
        ready, _, _ = select.select(list(peers), [], [], _IO_TIMEOUT_S)
        if not ready:
            return
        for sock in ready:
            data = sock.recv(262144)
            if not data:
                return
            peers[sock].sendall(data)


_shared: EgressProxy | None = None
_shared_lock = threading.Lock()


def shared() -> EgressProxy:
    """The process's proxy, started on first use. From then on, every OpenCV FFmpeg open
    of this process goes through it (its options are process-wide), and ``no_proxy`` is
    cleared so that no host is exempt."""
    global _shared
    with _shared_lock:
        if _shared is None:
            _shared = EgressProxy()
            os.environ.pop("no_proxy", None)
            os.environ.pop("NO_PROXY", None)
            log.info("source connections are checked by a local proxy on port %d",
                     _shared.port)
        return _shared


def running() -> EgressProxy | None:
    """The process's proxy if it has been started."""
    return _shared

"""A real web host for the source tests: answers fixed routes (redirects, HLS playlists, a
short MJPEG stream) on a loopback address of its own, and records every request it gets,
so a test can tell whether the service ever reached it."""

from __future__ import annotations

import ssl
import threading
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

#: A route answers (status, headers, body); called once per request.
Route = Callable[[], tuple[int, dict[str, str], bytes]]


def redirect(location: str) -> Route:
    return lambda: (302, {"Location": location}, b"")


def playlist(text: str) -> Route:
    return lambda: (200, {"Content-Type": "application/vnd.apple.mpegurl"}, text.encode())


def mjpeg(jpegs: list[bytes], repeat: int = 40) -> Route:
    boundary = "mohe-frame"
    parts = b"".join(
        f"--{boundary}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(j)}\r\n\r\n".encode()
        + j + b"\r\n" for j in jpegs * repeat
    )
    return lambda: (200, {"Content-Type": f"multipart/x-mixed-replace; boundary={boundary}"},
                    parts)


class _Handler(BaseHTTPRequestHandler):
    server: _Server

    def do_GET(self) -> None:
        host = self.server.owner
        with host.lock:
            host.hits.append(self.path)
        route = host.routes.get(self.path.split("?", 1)[0])
        status, headers, body = route() if route else (404, {}, b"no such route")
        try:
            self.send_response(status)
            for name, value in headers.items():
                self.send_header(name, value)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)
        except OSError:
            pass

    def log_message(self, format: str, *args: Any) -> None:
        pass


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    owner: WebHost


class WebHost:
    """Serves ``routes`` (path → Route) on ``address`` (a 127.x.y.z), a free port; over
    TLS with ``tls`` (a PEM file holding a certificate and its key)."""

    def __init__(self, address: str = "127.0.0.1", routes: dict[str, Route] | None = None,
                 tls: Path | None = None):
        self.routes: dict[str, Route] = dict(routes or {})
        self.hits: list[str] = []
        self.lock = threading.Lock()
        self._server = _Server((address, 0), _Handler)
        self._server.owner = self
        self.address = address
        self.port = self._server.server_address[1]
        self.scheme = "http"
        if tls is not None:
            context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
            context.load_cert_chain(tls)
            self._server.socket = context.wrap_socket(self._server.socket, server_side=True)
            self.scheme = "https"
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True,
                                        name="web-host")

    def url(self, path: str) -> str:
        return f"{self.scheme}://{self.address}:{self.port}{path}"

    def __enter__(self) -> WebHost:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=5)

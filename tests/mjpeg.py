"""A real MJPEG camera for the tests and the source bench: JPEG frames over HTTP as
``multipart/x-mixed-replace``, paced at a frame rate, on a loopback port; it can be killed
(every connection dropped at once) and started again on the same port."""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Sequence
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

BOUNDARY = "mohe-frame"


class _Handler(BaseHTTPRequestHandler):
    server: _Server

    def do_GET(self) -> None:
        self.send_response(200)
        self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}")
        self.send_header("Cache-Control", "no-cache")
        self.end_headers()
        owner = self.server.owner
        with owner.lock:
            owner.connections.add(self.connection)
        try:
            i = 0
            while not owner.stopping.is_set():
                jpeg = owner.frames[i % len(owner.frames)]
                head = (f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\n"
                        f"Content-Length: {len(jpeg)}\r\n\r\n").encode()
                self.wfile.write(head + jpeg + b"\r\n")
                self.wfile.flush()
                owner.frames_sent += 1
                i += 1
                owner.stopping.wait(1.0 / owner.fps)
        except OSError:
            pass
        finally:
            with owner.lock:
                owner.connections.discard(self.connection)

    def log_message(self, format: str, *args: Any) -> None:
        pass


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    owner: MjpegServer


class MjpegServer:
    """Serve ``frames`` (JPEG bytes, looped) at ``fps`` on 127.0.0.1:``port`` (0: a free one)."""

    def __init__(self, frames: Sequence[bytes], *, fps: float = 10.0, port: int = 0) -> None:
        if not frames:
            raise ValueError("need at least one JPEG frame")
        self.frames = list(frames)
        self.fps = fps
        self.port = port
        self.lock = threading.Lock()
        self.connections: set[socket.socket] = set()
        self.stopping = threading.Event()
        self.frames_sent = 0
        self._server: _Server | None = None
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/stream.mjpg"

    def start(self) -> MjpegServer:
        self.stopping.clear()
        self._server = _Server(("127.0.0.1", self.port), _Handler)
        self._server.owner = self
        self.port = self._server.server_address[1]
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True,
                                        name="mjpeg-server")
        self._thread.start()
        return self

    def kill(self) -> None:
        """Stop listening and drop every open connection, as a camera losing power would."""
        self.stopping.set()
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
        with self.lock:
            for conn in list(self.connections):
                with contextlib.suppress(OSError):
                    conn.shutdown(socket.SHUT_RDWR)
        if self._thread is not None:
            self._thread.join(timeout=5)
        deadline = time.monotonic() + 5
        while self.connections and time.monotonic() < deadline:
            time.sleep(0.02)

    def __enter__(self) -> MjpegServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.kill()

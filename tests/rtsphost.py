"""A real RTSP camera for the source tests, on a loopback address of its own: it answers
OPTIONS, DESCRIBE, SETUP and PLAY, then streams JPEG frames as RTP (RFC 2435) interleaved
in the RTSP connection (over TLS for rtsps); a test can make it answer any request
otherwise (a redirect, a UDP transport) or refuse requests naming another host (``strict``),
and it records every connection and request."""

from __future__ import annotations

import contextlib
import hashlib
import re
import select
import socket
import ssl
import threading
import time
from collections.abc import Callable
from pathlib import Path

#: Answers one request instead of the camera: (status, headers), or None for the camera's
#: own answer. Called with the connection's number (0 for the first), the method and URI.
Answer = Callable[[int, str, str], "tuple[int, dict[str, str]] | None"]
_REASONS = {200: "OK", 400: "Bad Request", 301: "Moved Permanently", 302: "Found", 303: "See Other",
            305: "Use Proxy", 307: "Temporary Redirect", 404: "Not Found"}


def redirect(location: str, *, after: int = 0) -> Answer:
    """Redirect every request to ``location``, from connection number ``after`` on."""
    return lambda n, method, uri: (302, {"Location": location}) if n >= after else None


def _rtp_jpeg(jpeg: bytes) -> tuple[int, int, bytes, bytes]:
    """(width, height, the two quantisation tables, the scan data) of a baseline 4:2:0 JPEG."""
    tables: dict[int, bytes] = {}
    width = height = 0
    at = 2
    while at < len(jpeg):
        marker, length = jpeg[at + 1], int.from_bytes(jpeg[at + 2:at + 4], "big")
        segment = jpeg[at + 4:at + 2 + length]
        if marker == 0xDB:
            for start in range(0, len(segment), 65):
                tables[segment[start] & 0x0F] = segment[start + 1:start + 65]
        elif marker == 0xC0:
            height, width = (int.from_bytes(segment[1:3], "big"),
                             int.from_bytes(segment[3:5], "big"))
        elif marker == 0xDA:
            scan = jpeg[at + 2 + length:]
            return width, height, tables[0] + tables[1], scan.removesuffix(b"\xff\xd9")
        at += 2 + length
    raise ValueError("not a baseline JPEG")


def _packets(jpeg: bytes, seq: int, timestamp: int) -> list[bytes]:
    """The interleaved RTP packets ($, channel 0, length) of one frame."""
    width, height, tables, scan = _rtp_jpeg(jpeg)
    out: list[bytes] = []
    for offset in range(0, len(scan), 1200):
        chunk = scan[offset:offset + 1200]
        last = offset + 1200 >= len(scan)
        rtp = bytes([0x80, (0x80 if last else 0) | 26]) + ((seq + len(out)) & 0xFFFF).to_bytes(
            2, "big") + (timestamp & 0xFFFFFFFF).to_bytes(4, "big") + b"mohe"
        header = b"\x00" + offset.to_bytes(3, "big") + bytes([1, 255, width // 8, height // 8])
        if offset == 0:
            header += b"\x00\x00" + len(tables).to_bytes(2, "big") + tables
        packet = rtp + header + chunk
        out.append(b"$\x00" + len(packet).to_bytes(2, "big") + packet)
    return out


class RtspHost:
    """An RTSP camera on ``address`` (a 127.x.y.z), a free port, streaming ``jpegs``
    (baseline 4:2:0, sides multiples of 8) at ``fps``; ``answer`` overrides its answers."""

    def __init__(self, address: str = "127.0.0.1", *, jpegs: list[bytes] | None = None,
                 answer: Answer | None = None, fps: float = 10.0,
                 tls: Path | None = None, digest: tuple[str, str] | None = None,
                 strict: bool = False) -> None:
        self.address = address
        self.jpegs = jpegs or []
        self.answer = answer
        self.fps = fps
        self.connections = 0
        self.requests: list[tuple[str, str]] = []
        self._lock = threading.Lock()
        self._listener = socket.create_server((address, 0))
        self.port = self._listener.getsockname()[1]
        self.digest = digest
        #: Answer 400 to a request whose URL names another host or port than its own.
        self.strict = strict
        self._tls: ssl.SSLContext | None = None
        if tls is not None:
            self._tls = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
            self._tls.load_cert_chain(tls)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._accept, daemon=True, name="rtsp-host")

    def url(self, path: str, userinfo: str = "") -> str:
        at = f"{userinfo}@" if userinfo else ""
        scheme = "rtsps" if self._tls else "rtsp"
        return f"{scheme}://{at}{self.address}:{self.port}{path}"

    def __enter__(self) -> RtspHost:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        with contextlib.suppress(OSError):
            self._listener.shutdown(socket.SHUT_RDWR)
        self._listener.close()
        self._thread.join(timeout=5)

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                client, _ = self._listener.accept()
            except OSError:
                return
            with self._lock:
                number = self.connections
                self.connections += 1
            threading.Thread(target=self._serve, args=(client, number), daemon=True).start()

    def _serve(self, plain: socket.socket, number: int) -> None:
        try:
            client = self._tls.wrap_socket(plain, server_side=True) if self._tls else plain
        except OSError:
            plain.close()
            return
        buffer = b""
        playing_since: float | None = None
        sent = 0
        with client:
            client.settimeout(5)
            while not self._stop.is_set():
                wait = 0.5 if playing_since is None else 0.0
                ready, _, _ = select.select([client], [], [], wait)
                if ready or (isinstance(client, ssl.SSLSocket) and client.pending()):
                    try:
                        data = client.recv(65536)
                    except OSError:
                        return
                    if not data:
                        return
                    buffer += data
                while b"\r\n\r\n" in buffer:
                    head, _, buffer = buffer.partition(b"\r\n\r\n")
                    reply, play = self._reply(number, head.decode("latin-1"))
                    try:
                        client.sendall(reply)
                    except OSError:
                        return
                    if play and self.jpegs:
                        playing_since = time.monotonic()
                if playing_since is not None and self.jpegs:
                    due = int((time.monotonic() - playing_since) * self.fps) + 1
                    try:
                        while sent < due:
                            jpeg = self.jpegs[sent % len(self.jpegs)]
                            for packet in _packets(jpeg, sent * 64, int(sent * 90000 / self.fps)):
                                client.sendall(packet)
                            sent += 1
                    except OSError:
                        return
                    time.sleep(0.01)

    def _authorized(self, method: str, headers: dict[str, str]) -> bool:
        """No credentials asked, or a valid Digest answer (RFC 2617, as the client names
        its URI)."""
        if self.digest is None:
            return True
        given = headers.get("authorization", "")
        if not given.startswith("Digest "):
            return False
        fields = {k: v.strip('"') for k, v in re.findall(r'(\w+)=("[^"]*"|[^,\s]+)', given)}
        user, password = self.digest

        def md5(text: str) -> str:
            return hashlib.md5(text.encode(), usedforsecurity=False).hexdigest()

        ha1, ha2 = md5(f"{user}:cam:{password}"), md5(f"{method}:{fields.get('uri', '')}")
        if fields.get("qop") == "auth":
            expected = md5(f"{ha1}:n0nce:{fields.get('nc')}:{fields.get('cnonce')}:auth:{ha2}")
        else:
            expected = md5(f"{ha1}:n0nce:{ha2}")
        return fields.get("username") == user and fields.get("response") == expected

    def _reply(self, number: int, head: str) -> tuple[bytes, bool]:
        lines = head.split("\r\n")
        method, uri, _ = ([*lines[0].split(" "), "", ""])[:3]
        headers = {n.strip().lower(): v.strip()
                   for n, _, v in (line.partition(":") for line in lines[1:])}
        with self._lock:
            self.requests.append((method, uri))
        status, extra, body, play = 200, dict[str, str](), b"", False
        custom = self.answer(number, method, uri) if self.answer else None
        if self.strict and uri != "*" and not uri.startswith(self.url("")):
            status = 400
        elif method != "OPTIONS" and not self._authorized(method, headers):
            status, extra = 401, {"WWW-Authenticate":
                                  'Digest realm="cam", nonce="n0nce", qop="auth"'}
        elif custom is not None:
            status, extra = custom
        elif method == "OPTIONS":
            extra = {"Public": "OPTIONS, DESCRIBE, SETUP, PLAY, TEARDOWN, GET_PARAMETER"}
        elif method == "DESCRIBE":
            body = (b"v=0\r\no=- 0 0 IN IP4 127.0.0.1\r\ns=mohe\r\nc=IN IP4 0.0.0.0\r\n"
                    b"t=0 0\r\nm=video 0 RTP/AVP 26\r\na=rtpmap:26 JPEG/90000\r\n"
                    b"a=control:track0\r\n")
            extra = {"Content-Type": "application/sdp", "Content-Base": uri.rstrip("/") + "/"}
        elif method == "SETUP":
            extra = {"Transport": "RTP/AVP/TCP;unicast;interleaved=0-1", "Session": "4242"}
        elif method == "PLAY":
            extra, play = {"Session": "4242"}, True
        extra = {"CSeq": headers.get("cseq", "0"), **extra, "Content-Length": str(len(body))}
        text = f"RTSP/1.0 {status} {_REASONS.get(status, 'Status')}\r\n" + "".join(
            f"{name}: {value}\r\n" for name, value in extra.items()) + "\r\n"
        return text.encode("latin-1") + body, play

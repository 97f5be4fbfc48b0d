"""RTSP sources held to the `SourcePolicy`: their redirects checked before the decoder
opens, and the decoder's own connection relayed so that it cannot be sent anywhere else.

FFmpeg's RTSP client follows a 3xx answer to any host and port, and has no option to stop
it. So a restricted open of an ``rtsp://`` or ``rtsps://`` source goes in two steps:

* `preflight`: our own OPTIONS and DESCRIBE on a plain socket (TLS for rtsps), each with
  the open timeout, the DESCRIBE authenticated (Digest or Basic) with the URL's credentials
  when the server asks, following at most `MAX_HOPS` redirects (301, 302, 303, 305, 307) whose
  ``Location`` the policy allows (`SourcePolicy.follows`: the source's own host or
  MOHE_SOURCE_HOSTS). Anything else, a refused redirect included, is `CANNOT_OPEN`.
* `RtspRelay`: the decoder opens ``rtsp://127.0.0.1:PORT/…`` (the checked URL's path,
  query and credentials), and the relay connects each of its connections to the checked
  host and port only. It rewrites the URLs the messages name (`_Urls`), so that the camera
  sees its own URL (a camera may refuse a request naming another host) and the decoder
  the relay's (``Content-Base``, ``Content-Location``, ``RTP-Info``, the SDP's controls),
  a digest answer re-computed for the camera's URL; it cuts the connection at any
  redirect (a 3xx answer, a REDIRECT request) or a
  transport other than RTP interleaved in the one TCP connection (a ``Transport:`` without
  ``/TCP`` and ``interleaved=``: a UDP transport would send packets where the server
  names). A server
  that answers the check plainly and redirects only the decoder's own request therefore
  makes the open fail; the decoder never connects anywhere else.

The relay speaks plain RTSP to the decoder on loopback and TLS to an rtsps server, without
verifying its certificate (as FFmpeg does by default: cameras mostly have self-signed ones).
"""

from __future__ import annotations

import base64
import contextlib
import hashlib
import logging
import re
import secrets
import select
import socket
import ssl
import threading
from urllib.parse import unquote, urljoin, urlsplit, urlunsplit

from app.core.urls import mask_url
from app.sources.policy import CANNOT_OPEN, Pins, SourcePolicy, SourceUnavailable

log = logging.getLogger("mohe.sources")

#: Redirects `preflight` follows (each one checked), at most this many in a row.
MAX_HOPS = 4
_REDIRECTS = (301, 302, 303, 305, 307)
_MAX_HEAD = 16 * 1024
_MAX_BODY = 256 * 1024
_DEFAULT_PORTS = {"rtsp": 554, "rtsps": 322}
_STATUS = re.compile(rb"RTSP/1\.\d (\d{3})")
_IDLE_S = 60.0
_CHALLENGE = re.compile(r'(\w+)=("[^"]*"|[^,\s]+)')


def _endpoint(url: str) -> tuple[str, int, bool]:
    """(host, port, TLS) of an rtsp(s) URL."""
    parts = urlsplit(url)
    scheme = parts.scheme.lower()
    if scheme not in _DEFAULT_PORTS or not parts.hostname:
        raise SourceUnavailable(CANNOT_OPEN)
    try:
        port = parts.port or _DEFAULT_PORTS[scheme]
    except ValueError:
        raise SourceUnavailable(CANNOT_OPEN) from None
    return parts.hostname, port, scheme == "rtsps"


def endpoint(url: str) -> tuple[str, int]:
    """(host, port) of an rtsp(s) URL (SourceUnavailable when it names none)."""
    host, port, _ = _endpoint(url)
    return host, port


def _connect(host: str, port: int, tls: bool, timeout_s: float,
             address: str | None = None, pins: Pins | None = None) -> socket.socket:
    """A connection to ``host`` (at ``address`` when given, else at its address in
    ``pins``: where its name was checked), TLS for rtsps."""
    if pins is not None and address is None:
        sock = pins.connect(host, port, timeout_s)
    else:
        sock = socket.create_connection((address or host, port), timeout=timeout_s)
    if not tls:
        return sock
    context = ssl.create_default_context()
    context.check_hostname = False
    context.verify_mode = ssl.CERT_NONE
    try:
        return context.wrap_socket(sock, server_hostname=host)
    except BaseException:
        sock.close()
        raise


def _request_uri(url: str) -> str:
    """The URL without its credentials, as an RTSP request line names it."""
    parts = urlsplit(url)
    netloc = parts.netloc.rpartition("@")[2]
    return urlunsplit(parts._replace(netloc=netloc, fragment=""))


def _read_message(sock: socket.socket) -> tuple[int, dict[str, str]]:
    """Read one RTSP answer (head and body); its status and headers (names lower case)."""
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = sock.recv(4096)
        if not chunk or len(data) > _MAX_HEAD:
            raise SourceUnavailable(CANNOT_OPEN)
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    matched = _STATUS.match(lines[0].encode("latin-1"))
    if matched is None:  # not an RTSP server
        raise SourceUnavailable(CANNOT_OPEN)
    headers = {}
    for line in lines[1:]:
        name, _, value = line.partition(":")
        key = name.strip().lower()
        if key == "www-authenticate" and value.strip().lower().startswith("digest"):
            key = "digest"  # a server may offer Basic and Digest: keep Digest
        headers[key] = value.strip()
    try:
        length = min(int(headers.get("content-length", "0")), _MAX_BODY)
    except ValueError:
        length = 0
    while len(body) < length:
        chunk = sock.recv(min(65536, length - len(body)))
        if not chunk:
            break
        body += chunk
    return int(matched.group(1)), headers


def _md5(text: str) -> str:
    return hashlib.md5(text.encode(), usedforsecurity=False).hexdigest()


def _digest_response(user: str, password: str, method: str, uri: str,
                     fields: dict[str, str]) -> str:
    """RFC 2617's ``response`` (MD5, with or without qop=auth) for ``fields`` (realm,
    nonce, and nc, cnonce with qop)."""
    ha1 = _md5(f"{user}:{fields.get('realm', '')}:{password}")
    ha2 = _md5(f"{method}:{uri}")
    nonce = fields.get("nonce", "")
    if fields.get("qop", "").strip('"') == "auth":
        return _md5(f"{ha1}:{nonce}:{fields.get('nc', '')}:{fields.get('cnonce', '')}:auth:{ha2}")
    return _md5(f"{ha1}:{nonce}:{ha2}")


def _authorization(url: str, method: str, uri: str, headers: dict[str, str]) -> str | None:
    """The answer to a 401's challenge (Digest, else Basic) with the URL's credentials."""
    parts = urlsplit(url)
    if parts.username is None:
        return None
    user, password = unquote(parts.username), unquote(parts.password or "")
    challenge = headers.get("digest")
    if challenge is None:
        pair = base64.b64encode(f"{user}:{password}".encode()).decode()
        return f"Basic {pair}"
    fields = dict(_CHALLENGE.findall(challenge[len("digest"):]))
    fields = {k.lower(): v.strip('"') for k, v in fields.items()}
    realm, nonce = fields.get("realm", ""), fields.get("nonce", "")
    answer = f'Digest username="{user}", realm="{realm}", nonce="{nonce}", uri="{uri}"'
    if "auth" in [q.strip() for q in fields.get("qop", "").split(",")]:
        cnonce = secrets.token_hex(8)
        response = _digest_response(user, password, method, uri, {
            "realm": realm, "nonce": nonce, "qop": "auth", "nc": "00000001", "cnonce": cnonce})
        answer += f', qop=auth, nc=00000001, cnonce="{cnonce}"'
    else:
        response = _digest_response(user, password, method, uri, fields | {"qop": ""})
    if "opaque" in fields:
        answer += f', opaque="{fields["opaque"]}"'
    return f'{answer}, response="{response}"'


def _ask(url: str, timeout_s: float, pins: Pins) -> tuple[int, str | None]:
    """OPTIONS then (unless it redirects) DESCRIBE on ``url``, answering one 401 with the
    URL's credentials: the last status and its ``Location`` (a camera may redirect only an
    authenticated request). Any other answer is the decoder's to deal with."""
    host, port, tls = _endpoint(url)
    uri = _request_uri(url)
    describe = "Accept: application/sdp\r\n"
    try:
        with _connect(host, port, tls, timeout_s, pins=pins) as sock:
            status, headers = 0, dict[str, str]()
            steps = [("OPTIONS", ""), ("DESCRIBE", describe)]
            for cseq in range(1, 4):
                if not steps:
                    break
                method, extra = steps.pop(0)
                sock.sendall(f"{method} {uri} RTSP/1.0\r\nCSeq: {cseq}\r\nUser-Agent: mohe\r\n"
                             f"{extra}\r\n".encode("latin-1"))
                status, headers = _read_message(sock)
                if status in _REDIRECTS:
                    break
                if status == 401 and method == "DESCRIBE" and "Authorization" not in extra:
                    answer = _authorization(url, method, uri, headers)
                    if answer is not None:
                        steps.append((method, f"{describe}Authorization: {answer}\r\n"))
            return status, headers.get("location")
    except (OSError, ValueError, UnicodeError):
        raise SourceUnavailable(CANNOT_OPEN) from None


def _with_userinfo(url: str, userinfo: str, origin: str) -> str:
    """A redirect on the source's own host keeps the source's credentials."""
    parts = urlsplit(url)
    if not userinfo or "@" in parts.netloc or (parts.hostname or "").lower() != origin:
        return url
    return urlunsplit(parts._replace(netloc=f"{userinfo}@{parts.netloc}"))


def preflight(policy: SourcePolicy, url: str, *, timeout_s: float,
              pins: Pins | None = None) -> str:
    """The URL the decoder is to open for ``url``: ``url`` itself, or where its checked
    redirects end (each host reached at its address in ``pins``, those of this open).
    SourceUnavailable (`CANNOT_OPEN`) when it does not answer as an RTSP server, or
    redirects where the policy does not allow, or more than `MAX_HOPS` times."""
    pins = pins or Pins(policy)
    origin = (urlsplit(url).hostname or "").lower()
    userinfo = urlsplit(url).netloc.rpartition("@")[0]
    for _ in range(MAX_HOPS + 1):
        status, location = _ask(url, timeout_s, pins)
        if status not in _REDIRECTS:
            return url
        if not location:
            raise SourceUnavailable(CANNOT_OPEN)
        try:
            target = urljoin(url, location)
        except ValueError:
            raise SourceUnavailable(CANNOT_OPEN) from None
        if not policy.follows(origin, target, schemes=("rtsp", "rtsps")):
            log.info("an RTSP source redirects to %s, not allowed", mask_url(target))
            raise SourceUnavailable(CANNOT_OPEN)
        url = _with_userinfo(target, userinfo, origin)
    raise SourceUnavailable(CANNOT_OPEN)


class RtspRelay:
    """A listener on 127.0.0.1 (``url``) that connects the decoder to ``target``'s host and
    port only, and cuts a connection whose server redirects or names another transport.
    `close` ends the listener and every connection."""

    def __init__(self, target: str, *, timeout_s: float, address: str | None = None) -> None:
        self.host, self.port, self.tls = _endpoint(target)
        #: Where the decoder's connections go: the address the host was checked at.
        self.address = address
        self.timeout_s = timeout_s
        #: Connections cut for a redirect or another transport.
        self.refused = 0
        self._listener = socket.create_server(("127.0.0.1", 0))
        parts = urlsplit(target)
        userinfo = parts.netloc.rpartition("@")[0]
        local = f"127.0.0.1:{self._listener.getsockname()[1]}"
        self.url = urlunsplit(("rtsp", f"{userinfo}@{local}" if userinfo else local,
                               parts.path, parts.query, ""))
        self._urls = _Urls(target, local, address)
        self._sockets: set[socket.socket] = set()
        self._lock = threading.Lock()
        self._closed = False
        threading.Thread(target=self._accept, name="mohe-rtsp-relay", daemon=True).start()

    def close(self) -> None:
        with self._lock:
            self._closed = True
            sockets = list(self._sockets)
        with contextlib.suppress(OSError):  # wakes the accepting thread, which then ends
            self._listener.shutdown(socket.SHUT_RDWR)
        self._listener.close()
        for sock in sockets:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
            sock.close()

    def _track(self, sock: socket.socket) -> bool:
        with self._lock:
            if self._closed:
                return False
            self._sockets.add(sock)
            return True

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self._listener.accept()
            except OSError:
                return
            if not self._track(client):
                client.close()
                return
            threading.Thread(target=self._serve, args=(client,), daemon=True,
                             name="mohe-rtsp-relay-connection").start()

    def _serve(self, client: socket.socket) -> None:
        upstream: socket.socket | None = None
        try:
            upstream = _connect(self.host, self.port, self.tls, self.timeout_s, self.address)
            if not self._track(upstream):
                return
            client.settimeout(_IDLE_S)
            upstream.settimeout(_IDLE_S)
            if not _splice(client, upstream, self._urls):
                self.refused += 1
                log.info("an RTSP source redirected the decoder or named another transport; "
                         "its connection was cut")
        except (OSError, ValueError):
            # OSError: either side went away; ValueError: the relay was closed meanwhile,
            # and select() was handed a socket whose descriptor is already gone.
            pass
        finally:
            for sock in (client, upstream):
                if sock is not None:
                    with self._lock:
                        self._sockets.discard(sock)
                    sock.close()


def _splice(client: socket.socket, upstream: socket.socket, urls: _Urls) -> bool:
    """Copy the decoder's messages to the server naming the camera's URL, and the server's
    back naming the relay's while `_ServerStream` lets them through; False when it cut
    them."""
    stream = _ServerStream(urls)
    requests = _ClientStream(urls)
    while True:
        ready, _, _ = select.select([client, upstream], [], [], _IDLE_S)
        if not ready:
            return True
        for sock in ready:
            data = sock.recv(262144)
            if sock is upstream and isinstance(sock, ssl.SSLSocket):
                while sock.pending():
                    data += sock.recv(sock.pending())
            if not data:
                return True
            if sock is client:
                forward = requests.feed(data)
                if forward is None:
                    return False
                if forward:
                    upstream.sendall(forward)
                continue
            allowed = stream.feed(data)
            if allowed is None:
                return False
            if allowed:
                client.sendall(allowed)


_URL = re.compile(r"(rtsps?)://([^/\s;,\"'<>]+)", re.IGNORECASE)


class _Urls:
    """The camera's URL and the relay's: what the decoder sends names the relay
    (``rtsp://127.0.0.1:PORT/…``) and goes out naming the camera (its own scheme, host and
    port, as its URL gives them), what the camera sends back naming itself (its host, or
    the address it was reached at) comes in naming the relay."""

    def __init__(self, camera: str, relay: str, address: str | None) -> None:
        parts = urlsplit(camera)
        self.camera = f"{parts.scheme.lower()}://{parts.netloc.rpartition('@')[2]}"
        host, port, _ = _endpoint(camera)
        self._camera_names = {host.lower(), (address or host).lower()}
        self._camera_port = port
        self.relay = f"rtsp://{relay}"
        self._relay = _split_netloc(relay)
        user = parts.username
        self.credentials = None if user is None else (unquote(user),
                                                      unquote(parts.password or ""))

    def to_camera(self, text: str) -> str:
        return _URL.sub(lambda m: self.camera if _split_netloc(m[2]) == self._relay
                        else m[0], text)

    def to_decoder(self, text: str) -> str:
        def swap(m: re.Match[str]) -> str:
            host, port = _split_netloc(m[2], _DEFAULT_PORTS.get(m[1].lower(), 0))
            camera = host in self._camera_names and port == self._camera_port
            return self.relay if camera else m[0]

        return _URL.sub(swap, text)


def _split_netloc(netloc: str, default_port: int = 0) -> tuple[str, int]:
    """(host lower case, port) of a URL's netloc (its userinfo ignored)."""
    hostport = netloc.rpartition("@")[2]
    if hostport.startswith("["):
        host, _, rest = hostport[1:].partition("]")
        port = rest.removeprefix(":")
    else:
        host, _, port = hostport.partition(":")
    return host.lower(), int(port) if port.isdigit() else default_port


def _messages(buffer: bytes) -> tuple[list[tuple[bool, bytes]], bytes] | None:
    """The complete interleaved packets (False, bytes) and RTSP messages (True, head and
    body) at the start of ``buffer``, and what is left; None for a head too long."""
    out: list[tuple[bool, bytes]] = []
    while buffer:
        if buffer[:1] == b"$":
            if len(buffer) < 4:
                break
            end, message = 4 + int.from_bytes(buffer[2:4], "big"), False
        else:
            head_end = buffer.find(b"\r\n\r\n")
            if head_end < 0:
                if len(buffer) > _MAX_HEAD:
                    return None
                break
            head = buffer[:head_end].decode("latin-1")
            end, message = head_end + 4 + _content_length(head), True
        if len(buffer) < end:
            break
        out.append((message, buffer[:end]))
        buffer = buffer[end:]
    return out, buffer


def _with_body(head: str, body: bytes) -> bytes:
    """The message with ``body`` and a Content-Length that says its length."""
    first, *lines = head.split("\r\n")
    kept = [line for line in lines
            if line.partition(":")[0].strip().lower() != "content-length"]
    if body:
        kept.append(f"Content-Length: {len(body)}")
    return "\r\n".join([first, *kept]).encode("latin-1") + b"\r\n\r\n" + body


class _ClientStream:
    """The decoder's requests, naming the camera's URL instead of the relay's; a Digest
    answer re-computed for the URL the camera sees (with the source's credentials)."""

    def __init__(self, urls: _Urls) -> None:
        self._urls = urls
        self._buffer = b""

    def feed(self, data: bytes) -> bytes | None:
        """The bytes complete so far, rewritten; None: a head too long to be RTSP."""
        split = _messages(self._buffer + data)
        if split is None:
            return None
        messages, self._buffer = split
        return b"".join(self._request(raw) if message else raw for message, raw in messages)

    def _request(self, raw: bytes) -> bytes:
        head, _, body = raw.partition(b"\r\n\r\n")
        first, *lines = head.decode("latin-1").split("\r\n")
        method = first.split(" ", 1)[0]
        out = [self._urls.to_camera(first)]
        for line in lines:
            name, _, value = line.partition(":")
            if name.strip().lower() == "authorization":
                out.append(f"{name}: {self._answer(method, value.strip())}")
            else:
                out.append(self._urls.to_camera(line))
        return "\r\n".join(out).encode("latin-1") + b"\r\n\r\n" + body

    def _answer(self, method: str, value: str) -> str:
        """A Digest answer for the camera's URL; anything else as it is."""
        credentials = self._urls.credentials
        if credentials is None or not value.lower().startswith("digest"):
            return value
        fields = {k.lower(): v.strip('"') for k, v in _CHALLENGE.findall(value[6:])}
        if fields.get("algorithm", "MD5").upper() != "MD5" or "uri" not in fields:
            return value
        uri = self._urls.to_camera(fields["uri"])
        if uri == fields["uri"]:
            return value
        response = _digest_response(*credentials, method, uri, fields)
        value = re.sub(r'(\buri=)("[^"]*"|[^,\s]+)', lambda m: f'{m[1]}"{uri}"', value)
        return re.sub(r'(\bresponse=)("[^"]*"|[^,\s]+)', lambda m: f'{m[1]}"{response}"',
                      value)


class _ServerStream:
    """Splits the server's bytes into interleaved packets (``$``, channel, length) and RTSP
    messages, and passes on only what keeps the decoder on this connection, naming the
    relay's URL where the camera names its own."""

    def __init__(self, urls: _Urls | None = None) -> None:
        self._buffer = b""
        self._urls = urls

    def feed(self, data: bytes) -> bytes | None:
        """The bytes complete and allowed so far; None: a redirect or another transport."""
        self._buffer += data
        head_end = self._buffer.find(b"\r\n\r\n")
        if self._buffer[:1] != b"$" and head_end >= 0 and not _allowed(
                self._buffer[:head_end].decode("latin-1")):
            return None  # refused on its head, before its body arrives
        split = _messages(self._buffer)
        if split is None:
            return None
        messages, self._buffer = split
        out = []
        for message, raw in messages:
            if message:
                head, _, body = raw.partition(b"\r\n\r\n")
                if not _allowed(head.decode("latin-1")):
                    return None
                raw = self._answer(head.decode("latin-1"), body)
            out.append(raw)
        return b"".join(out)

    def _answer(self, head: str, body: bytes) -> bytes:
        if self._urls is None:
            return head.encode("latin-1") + b"\r\n\r\n" + body
        head = self._urls.to_decoder(head)
        sdp = any(line.partition(":")[0].strip().lower() == "content-type"
                  and "application/sdp" in line.lower() for line in head.split("\r\n"))
        if sdp:
            body = self._urls.to_decoder(body.decode("latin-1")).encode("latin-1")
            return _with_body(head, body)
        return head.encode("latin-1") + b"\r\n\r\n" + body


def _content_length(head: str) -> int:
    for line in head.split("\r\n")[1:]:
        name, _, value = line.partition(":")
        if name.strip().lower() == "content-length":
            with contextlib.suppress(ValueError):
                return max(0, int(value.strip()))
    return 0


def _allowed(head: str) -> bool:
    """A server message that neither redirects the decoder nor sets up another transport."""
    first, *lines = head.split("\r\n")
    words = first.split(" ")
    if words[0].upper() == "REDIRECT":
        return False
    if words[0].upper().startswith("RTSP/") and len(words) > 1 and words[1][:1] == "3":
        return False
    for line in lines:
        name, _, value = line.partition(":")
        spec = value.lower()
        if name.strip().lower() == "transport" and not (
                "/tcp" in spec and "interleaved=" in spec):
            return False
    return True

"""Which sources the service may open: file sources under the source folders, network
sources on the allowed hosts, redirects and HLS playlists held to the same rules.

A profile's ``source`` is written by whoever can PUT a camera, so without limits it reads
any local video or image (``/home/…/x.mp4``) and makes the service GET any host:port. The
`SourcePolicy` decides, once when a profile is PUT (`SourcePolicy.check`, a 422 naming
``source.url``) and again at every open (`SourcePolicy.open_target`, after symlinks and
``..`` are resolved and redirects followed):

* a file source must resolve to a path under one of the source folders (MOHE_SOURCE_DIRS);
  a relative one is taken from MOHE_HOME;
* a network source's host must be on MOHE_SOURCE_HOSTS when that is set;
* an HTTP redirect, and every URI of an HLS playlist, must stay on the source's own host or
  on MOHE_SOURCE_HOSTS; the decoder itself follows no redirect (`DECODER_OPTIONS`);
* an RTSP redirect likewise, checked by our own requests before the decoder opens, and
  the decoder's own RTSP connection relayed to the checked host only (`app.sources.rtsp`);
* every connection of one open goes to the address its host name resolved to when it was
  checked (`Pins`: each name resolved once per open, by the policy's ``resolve``), so a
  name re-pointed between the check and the connection (DNS rebinding) is never followed;
  with MOHE_SOURCE_HOSTS set, a listed name must resolve to an ordinary address: a
  loopback, link-local (cloud metadata), unspecified, multicast or reserved one only when
  the list names that address itself;
* every failure to open says the same `CANNOT_OPEN`, whatever the path or the reason, so
  the answer tells nothing about the host's files; the service's policy also reports a
  failed network open no sooner than the open timeout (`steady_failures`), so that how
  long a failure takes does not tell a closed port from an open one.
"""

from __future__ import annotations

import base64
import http.client
import ipaddress
import logging
import re
import socket
import ssl
import stat
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn
from urllib.parse import unquote, urljoin, urlsplit, urlunsplit

from app.core.errors import MoheError
from app.core.urls import file_path, mask_url, source_kind

if TYPE_CHECKING:
    from app.core.config import Settings

#: The one reason given for a source that cannot be opened.
CANNOT_OPEN = "cannot open the source"
#: Options of every decoder open: no redirects (`SourcePolicy` follows them itself), and only
#: the protocols a source needs (nested opens, such as HLS segments, inherit the list).
DECODER_OPTIONS = {
    "rtsp_transport": "tcp",
    "max_redirects": "0",
    "protocol_whitelist": "file,http,https,httpproxy,tcp,tls,rtsp,rtsps,rtp,srtp,udp,crypto",
}
log = logging.getLogger("mohe.sources")
_MAX_REDIRECTS = 5
_MAX_PLAYLISTS = 16
_PLAYLIST_BYTES = 1024 * 1024
_HLS_MAGIC = b"#EXTM3U"
_DEFAULT_PORTS = {"http": 80, "https": 443, "rtsp": 554, "rtsps": 322}
_URI_ATTRIBUTE = re.compile(r'URI="([^"]*)"')
_FOLDERS_HINT = ("under the source folders (MOHE_SOURCE_DIRS; by default media/ in the "
                 "calibrations folder and var/ in MOHE_HOME)")


class SourceUnavailable(Exception):
    """The source could not be opened or read; ``str`` is safe to show (URL masked)."""


class SourceRefused(SourceUnavailable, MoheError):
    """A source the policy never opens (422 naming ``source.url``); retrying cannot help."""

    status = 422
    code = "source_not_allowed"


@dataclass(frozen=True)
class HostRule:
    """One MOHE_SOURCE_HOSTS entry: ``host``, ``host:port``, ``[v6]:port`` or ``*.domain``."""

    host: str
    port: int | None = None
    subdomains: bool = False

    @classmethod
    def parse(cls, entry: str) -> HostRule:
        entry = entry.strip().lower()
        subdomains = entry.startswith("*.")
        if subdomains:
            entry = entry[2:]
        if entry.startswith("["):
            host, _, rest = entry[1:].partition("]")
            port = rest.removeprefix(":")
        else:
            host, _, port = entry.partition(":")
        return cls(host, int(port) if port else None, subdomains)

    def matches(self, host: str, port: int) -> bool:
        if self.port is not None and self.port != port:
            return False
        if self.subdomains:
            return host.endswith("." + self.host)
        return host == self.host


def _host_port(url: str) -> tuple[str, int]:
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError:
        raise SourceRefused("source.url: not a valid URL (its host or port)") from None
    if not parts.hostname:
        raise SourceRefused("source.url: a network source needs a host")
    return parts.hostname.lower(), port or _DEFAULT_PORTS.get(parts.scheme.lower(), 0)


#: Resolves a host name for a TCP port: its addresses (IPv4 or IPv6 text), best first.
Resolver = Callable[[str, int], list[str]]


def system_resolver(host: str, port: int) -> list[str]:
    """The system's answer (getaddrinfo), each address once, in its order."""
    infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    return list(dict.fromkeys(str(info[4][0]) for info in infos))


def _literal(host: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    try:
        return ipaddress.ip_address(host.strip("[]"))
    except ValueError:
        return None


def special_address(address: str) -> bool:
    """A loopback, link-local (cloud metadata among them), unspecified, multicast or
    reserved address: none a camera on the network has."""
    ip = _literal(address)
    if ip is None:
        return True
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    return bool(ip.is_loopback or ip.is_link_local or ip.is_unspecified or ip.is_multicast
                or ip.is_reserved)


@dataclass(frozen=True)
class SourcePolicy:
    """home: where relative file sources are taken from; dirs: folders file sources may lie
    under (None: anywhere, as for the CLI's own files); hosts: allowed network hosts (None:
    any host); any_redirect: follow a redirect or playlist to any host (the CLI, whose user
    names their own URL); detailed: name a missing file in the error (the CLI's user asks
    about their own files; the service says `CANNOT_OPEN` whatever the reason); egress:
    send every HTTP(S) connection of the decoders through the egress proxy, which holds
    them to `follows` (the service); steady_failures: a network source that cannot be
    opened is reported no sooner than the open timeout after the open began (the
    service); resolve: how host names are resolved (the system's resolver)."""

    home: Path = Path()
    dirs: tuple[Path, ...] | None = None
    hosts: tuple[HostRule, ...] | None = None
    any_redirect: bool = False
    detailed: bool = False
    egress: bool = False
    steady_failures: bool = False
    resolve: Resolver = field(default=system_resolver, compare=False, repr=False)

    @classmethod
    def from_settings(cls, settings: Settings) -> SourcePolicy:
        """The service's policy: MOHE_SOURCE_DIRS (or its defaults), MOHE_SOURCE_HOSTS."""
        hosts = tuple(HostRule.parse(h) for h in settings.source_hosts) or None
        return cls(settings.home, tuple(settings.source_folders), hosts, egress=True,
                   steady_failures=True)

    # -- the checks -------------------------------------------------------------------

    def check(self, url: str) -> None:
        """Refuse (SourceRefused, naming ``source.url``) a source this policy never opens;
        says nothing about whether a file exists."""
        try:
            kind = source_kind(url)
        except ValueError as exc:
            raise SourceRefused(f"source.url: {exc}") from None
        if kind == "file":
            self.file_target(url)
            return
        host, port = _host_port(url)
        if self.hosts is not None and not self._listed(host, port):
            raise SourceRefused(f"source.url: host {host!r} is not in MOHE_SOURCE_HOSTS")

    def file_target(self, url: str) -> Path:
        """The resolved path of a file source (symlinks and ``..`` followed), refused unless
        it lies under a source folder."""
        path = file_path(url)
        if not path.is_absolute():
            path = self.home / path
        try:
            resolved = path.resolve()
        except (OSError, ValueError, RuntimeError):  # a NUL byte, a symlink loop
            raise SourceRefused(f"source.url: a file source must lie {_FOLDERS_HINT}") from None
        if self.dirs is not None and not any(
            resolved.is_relative_to(folder.resolve()) for folder in self.dirs
        ):
            raise SourceRefused(f"source.url: a file source must lie {_FOLDERS_HINT}")
        return resolved

    def pin(self, host: str, port: int) -> str:
        """The address connections to ``host``:``port`` go to: ``host`` itself when it is
        an address, else the first address it resolves to that the policy allows.
        SourceUnavailable (`CANNOT_OPEN`) when it does not resolve or resolves to no
        allowed address."""
        return self.addresses(host, port)[0]

    def addresses(self, host: str, port: int) -> list[str]:
        """Every address of ``host``:``port`` the policy allows, in the resolver's order
        (at least one; SourceUnavailable as `pin`)."""
        if _literal(host) is not None:
            return [host.strip("[]")]
        try:
            resolved = self.resolve(host, port)
        except (OSError, UnicodeError, ValueError):
            raise SourceUnavailable(CANNOT_OPEN) from None
        allowed = [a for a in resolved if self._address_allowed(a, port)]
        if not allowed:
            log.info("source host %s resolves to %s, not allowed (MOHE_SOURCE_HOSTS)", host,
                     ", ".join(resolved) or "nothing")
            raise SourceUnavailable(CANNOT_OPEN)
        return allowed

    def _address_allowed(self, address: str, port: int) -> bool:
        if _literal(address) is None:
            return False
        if self.hosts is None or not special_address(address):
            return True
        return self._listed(address.lower(), port)

    def open_target(self, url: str, *, timeout_s: float, pins: Pins | None = None) -> str:
        """What the decoder opens for ``url``: a checked, resolved file path, or the URL at
        the end of its checked redirects (each host connected to at its address in
        ``pins``, those of this open). SourceUnavailable (`CANNOT_OPEN`) when it cannot be
        opened, SourceRefused when the policy forbids it."""
        self.check(url)
        if source_kind(url) == "file":
            path = self.file_target(url)
            try:
                if not stat.S_ISREG(path.stat().st_mode):  # a folder, a FIFO, a device
                    raise IsADirectoryError
                with path.open("rb") as handle:
                    head = handle.read(len(_HLS_MAGIC))
            except OSError:
                if self.detailed and not path.is_file():
                    raise SourceUnavailable(f"video file {str(path)!r} not found") from None
                raise SourceUnavailable(CANNOT_OPEN) from None
            if head == _HLS_MAGIC:  # a local playlist would name files or hosts of its own
                raise SourceUnavailable(CANNOT_OPEN)
            return str(path)
        if source_kind(url) == "http":
            return _HttpCheck(self, url, timeout_s, pins or Pins(self)).run()
        return url

    def _listed(self, host: str, port: int) -> bool:
        return self.hosts is not None and any(r.matches(host, port) for r in self.hosts)

    def follows(self, origin: str, url: str, *,
                schemes: tuple[str, ...] = ("http", "https")) -> bool:
        """May a source on host ``origin`` be sent on to ``url`` (a redirect, a playlist
        entry)? Only one of ``schemes``, and only to the same host, or, when MOHE_SOURCE_HOSTS
        is set, only to a host and port it allows."""
        try:
            if urlsplit(url).scheme.lower() not in schemes:
                return False
            if self.any_redirect:
                return True
            host, port = _host_port(url)
        except (SourceRefused, ValueError):
            return False
        if self.hosts is not None:  # the list names ports too: the same host is not enough
            return self._listed(host, port)
        return host == origin


#: The service runs with this policy unless told otherwise; the CLI opens its user's own.
UNRESTRICTED = SourcePolicy(any_redirect=True, detailed=True)


class Pins:
    """Where the connections of one open go: each host name resolved once and checked
    (`SourcePolicy.addresses`), then every connection to it (the check's requests, the
    decoder's through the egress proxy or the RTSP relay) made to one of those addresses:
    the first that answers the first connection, from then on that one. Thread-safe."""

    def __init__(self, policy: SourcePolicy) -> None:
        self._policy = policy
        self._addresses: dict[tuple[str, int], list[str]] = {}
        self._lock = threading.Lock()

    def _candidates(self, host: str, port: int) -> list[str]:
        key = (host.lower(), port)
        with self._lock:
            known = self._addresses.get(key)
        if known is None:
            resolved = self._policy.addresses(host, port)
            with self._lock:
                known = self._addresses.setdefault(key, resolved)
        return list(known)

    def address(self, host: str, port: int) -> str:
        """The address of ``host``:``port`` for this open (SourceUnavailable as `pin`)."""
        return self._candidates(host, port)[0]

    def connect(self, host: str, port: int, timeout_s: float) -> socket.socket:
        """A TCP connection to ``host``:``port`` at its pinned address (the first of its
        checked addresses that answers, which stays the pinned one)."""
        failure: OSError | None = None
        for address in self._candidates(host, port):
            try:
                sock = socket.create_connection((address, port), timeout=timeout_s)
            except OSError as exc:
                failure = exc
                continue
            with self._lock:
                self._addresses[(host.lower(), port)] = [address]
            return sock
        raise failure if failure is not None else OSError(f"{host} has no address")


class _HttpCheck:
    """Follows an HTTP source's redirects and reads its HLS playlists, checking each URL."""

    def __init__(self, policy: SourcePolicy, url: str, timeout_s: float, pins: Pins) -> None:
        self.policy = policy
        self.pins = pins
        self.origin = _host_port(url)[0]
        self.url = url
        self.timeout_s = timeout_s
        self.userinfo = urlsplit(url).netloc.rpartition("@")[0]
        self.fetched = 0

    def run(self) -> str:
        try:
            final, body = self._follow(self.url)
            if body.startswith(_HLS_MAGIC):
                self._check_playlist(final, body, depth=0)
        except ValueError:  # a Location or playlist entry that is not a URL
            raise SourceUnavailable(CANNOT_OPEN) from None
        return final

    def _follow(self, url: str) -> tuple[str, bytes]:
        """The URL after its redirects (each checked) and the start of its body."""
        for _ in range(_MAX_REDIRECTS + 1):
            status, location, body = self._get(url)
            if status not in (301, 302, 303, 307, 308) or not location:
                return url, body
            target = urljoin(url, location)
            if not self.policy.follows(self.origin, target):
                _refused("an HTTP source redirects", target)
            url = self._with_userinfo(target)
        raise SourceUnavailable(CANNOT_OPEN)

    def _with_userinfo(self, url: str) -> str:
        parts = urlsplit(url)
        if not self.userinfo or "@" in parts.netloc or parts.hostname != self.origin:
            return url
        return urlunsplit(parts._replace(netloc=f"{self.userinfo}@{parts.netloc}"))

    def _get(self, url: str) -> tuple[int, str | None, bytes]:
        self.fetched += 1
        parts = urlsplit(url)
        connection: http.client.HTTPConnection
        if parts.scheme.lower() == "https":
            # Certificates verified, as the decoder verifies them (system CAs, SSL_CERT_FILE).
            connection = http.client.HTTPSConnection(
                parts.hostname or "", parts.port, timeout=self.timeout_s,
                context=ssl.create_default_context())
        else:
            connection = http.client.HTTPConnection(parts.hostname or "", parts.port,
                                                    timeout=self.timeout_s)
        target = (parts.path or "/") + (f"?{parts.query}" if parts.query else "")
        headers = {"User-Agent": "mohe", "Accept": "*/*"}
        if parts.username is not None:
            pair = f"{unquote(parts.username)}:{unquote(parts.password or '')}"
            headers["Authorization"] = "Basic " + base64.b64encode(pair.encode()).decode()
        try:
            # To the address the name was checked at; the Host header (and TLS) name it.
            host, port = _host_port(url)
            connection._create_connection = (  # type: ignore[attr-defined]
                lambda _address, timeout, *_: self.pins.connect(host, port, timeout))
            connection.request("GET", target, headers=headers)
            response = connection.getresponse()
            head = response.read(len(_HLS_MAGIC))
            body = head + response.read(_PLAYLIST_BYTES) if head == _HLS_MAGIC else head
            return response.status, response.getheader("Location"), body
        except (OSError, http.client.HTTPException, ValueError):
            raise SourceUnavailable(CANNOT_OPEN) from None
        finally:
            connection.close()

    def _check_playlist(self, base: str, body: bytes, depth: int) -> None:
        for uri, nested in _playlist_uris(body.decode("utf-8", "replace")):
            target = urljoin(base, uri)
            if not self.policy.follows(self.origin, target):
                _refused("an HLS playlist names", target)
            if nested and depth < 2 and self.fetched < _MAX_PLAYLISTS:
                final, child = self._follow(target)
                if child.startswith(_HLS_MAGIC):
                    self._check_playlist(final, child, depth + 1)


def _refused(what: str, target: str) -> NoReturn:
    """Refuse a redirect or playlist entry: the log names it for the operator, the answer is
    `CANNOT_OPEN` (it must not tell a scan which step failed)."""
    log.info("%s %s, not allowed (MOHE_SOURCE_HOSTS)", what, mask_url(target))
    raise SourceUnavailable(CANNOT_OPEN)


def _playlist_uris(text: str) -> Iterable[tuple[str, bool]]:
    """Every URI an HLS playlist names, and whether it is a playlist itself."""
    variant_next = False
    for raw in text.splitlines():
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            nested = line.startswith(("#EXT-X-MEDIA:", "#EXT-X-I-FRAME-STREAM-INF:"))
            for uri in _URI_ATTRIBUTE.findall(line):
                yield uri, nested
            variant_next = line.startswith("#EXT-X-STREAM-INF")
            continue
        yield line, variant_next or urlsplit(line).path.lower().endswith((".m3u8", ".m3u"))
        variant_next = False

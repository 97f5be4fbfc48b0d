"""Source URLs: what kind each is, and the form that may be logged or returned.

A camera URL often carries a password (``rtsp://admin:secret@10.0.0.5/stream1``); it must
never reach a log line, an API response or an event. `mask_url` is the only form of a URL
that leaves this package.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Literal
from urllib.parse import urlsplit, urlunsplit

SourceKind = Literal["rtsp", "http", "file"]

_NETWORK_SCHEMES: dict[str, SourceKind] = {
    "rtsp": "rtsp", "rtsps": "rtsp", "http": "http", "https": "http",
}


def source_kind(url: str) -> SourceKind:
    """``rtsp`` (rtsp://, rtsps://), ``http`` (http(s):// MJPEG or a video) or ``file``.

    Raises ValueError naming the scheme for any other ``scheme://`` URL.
    """
    if "://" not in url:
        return "file"
    scheme = url.split("://", 1)[0].lower()
    if scheme == "file":
        return "file"
    kind = _NETWORK_SCHEMES.get(scheme)
    if kind is None:
        allowed = ", ".join(f"{s}://" for s in _NETWORK_SCHEMES)
        raise ValueError(f"unsupported source scheme {scheme!r}; use {allowed} or a file path")
    return kind


def file_path(url: str) -> Path:
    """The local path of a ``file`` source (a plain path or ``file:///…``)."""
    return Path(urlsplit(url).path) if url.lower().startswith("file://") else Path(url)


def mask_url(url: str) -> str:
    """The URL with its password replaced by ``***`` (``rtsp://user:***@host/…``).

    A user name alone is kept; a URL without credentials comes back unchanged. Query
    parameters named like secrets (``password``, ``pass``, ``pwd``, ``token``, ``key``,
    ``auth``) are masked too, since some cameras take their credentials there.
    """
    if "://" not in url:
        return url
    parts = urlsplit(url)
    netloc = parts.netloc
    if "@" in netloc:
        userinfo, host = netloc.rsplit("@", 1)
        user = userinfo.split(":", 1)[0]
        netloc = f"{user}:***@{host}" if ":" in userinfo else f"{user}@{host}"
    query = "&".join(_mask_parameter(p) for p in parts.query.split("&")) if parts.query else ""
    return urlunsplit((parts.scheme, netloc, parts.path, query, parts.fragment))


_SECRET_PARAMETERS = frozenset({"password", "pass", "pwd", "passwd", "token", "key", "auth"})


def _mask_parameter(pair: str) -> str:
    name, sep, value = pair.partition("=")
    if sep and value and name.lower() in _SECRET_PARAMETERS:
        return f"{name}=***"
    return pair


_CREDENTIALS_IN_TEXT = re.compile(r"(\b[a-zA-Z][a-zA-Z0-9+.-]*://[^\s:/@'\"]*):[^\s@'\"]*@")


def mask_text(text: str) -> str:
    """``text`` with the password of every ``scheme://user:password@`` in it masked (for
    messages that quote a whole value, such as a validation error's input)."""
    return _CREDENTIALS_IN_TEXT.sub(r"\1:***@", text)

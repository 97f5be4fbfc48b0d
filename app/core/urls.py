"""Source URLs: what kind each is, and the form that may be logged or returned.

A camera URL often carries a password (``rtsp://admin:secret@10.0.0.5/stream1``); it must
never reach a log line, an API response or an event. `mask_url` (`app.core.redact`,
re-exported here) is the only form of a URL that leaves the service.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal
from urllib.parse import urlsplit

from app.core.redact import mask_text, mask_url

__all__ = ["SourceKind", "file_path", "mask_text", "mask_url", "source_kind"]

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

"""Errors a client can act on: each carries an HTTP status, a stable code and a detail."""

from __future__ import annotations

import reprlib
from collections.abc import Iterable, Mapping
from typing import Any

from pydantic import ValidationError

from app.core.redact import is_secret_name, mask_text

_SHORT_REPR = reprlib.Repr()
_SHORT_REPR.maxlevel = 4
_SHORT_REPR.maxlist = _SHORT_REPR.maxtuple = _SHORT_REPR.maxdict = _SHORT_REPR.maxset = 6
_SHORT_REPR.maxstring = 2000
_SHORT_REPR.maxother = 200

#: Where FastAPI says a value came from: not part of the field's name for the user.
_SOURCES = frozenset({"query", "path", "body", "header"})


class MoheError(Exception):
    """Base error: ``status`` (HTTP), ``code`` (stable, machine-readable), ``detail`` (human)."""

    status: int = 400
    code: str = "bad_request"

    def __init__(self, detail: str, *, code: str | None = None, status: int | None = None) -> None:
        super().__init__(detail)
        self.detail = detail
        if code is not None:
            self.code = code
        if status is not None:
            self.status = status

    def __repr__(self) -> str:
        name = type(self).__name__
        return f"{name}(status={self.status}, code={self.code!r}, detail={self.detail!r})"

    def to_dict(self) -> dict[str, str]:
        """The JSON error body every endpoint returns: {"error": code, "detail": message}."""
        return error_body(self.code, self.detail)


class ImageError(MoheError):
    """The bytes are not a decodable image (400)."""

    status = 400
    code = "invalid_image"


class UnsupportedMediaType(MoheError):
    """The declared content type is not one we take (415)."""

    status = 415
    code = "unsupported_media_type"


class PayloadTooLarge(MoheError):
    """Upload bytes or decoded pixels over the configured limit (413)."""

    status = 413
    code = "payload_too_large"


class UnknownCamera(MoheError):
    """No camera profile with that id (404)."""

    status = 404
    code = "unknown_camera"


class CameraUnavailable(MoheError):
    """The camera's profile failed to load (503 with the reason)."""

    status = 503
    code = "camera_unavailable"


class InvalidOption(MoheError):
    """A query or stream option is out of range or unknown (422)."""

    status = 422
    code = "invalid_option"


class NotReady(MoheError):
    """Profiles or detector sessions are not loaded yet (503)."""

    status = 503
    code = "not_ready"


class InferenceFailed(MoheError):
    """The detector session failed on this request (503); the next request is served."""

    status = 503
    code = "inference_failed"


def _bounded_repr(value: Any) -> str:
    """``repr`` of a few items of a container and at most 2000 characters of a string: the
    message shows 60 characters, and the repr of a huge body (then masked) would cost more
    than refusing it."""
    if isinstance(value, str):
        return repr(value[:2000])
    return _SHORT_REPR.repr(value)


def validation_detail(
    errors: ValidationError | Iterable[Mapping[str, Any]], *, allowed: Iterable[str] = ()
) -> str:
    """One line per problem, ``field: reason (got value)``, without pydantic's doc links.

    Takes a pydantic ValidationError or the ``errors()`` list of one (FastAPI's
    RequestValidationError gives the same dicts). ``allowed`` names the keys a model
    takes, for the message about an unknown one.
    """
    items = errors.errors() if isinstance(errors, ValidationError) else errors
    known = ", ".join(sorted(allowed))
    parts = []
    for err in items:
        where = ".".join(str(p) for p in err.get("loc", ()) if p not in _SOURCES)
        message = str(err.get("msg", "invalid")).removeprefix("Value error, ")
        if err.get("type") == "extra_forbidden":
            message = "unknown key" + (f"; allowed: {known}" if known else "")
        got = mask_text(_bounded_repr(err.get("input")))
        got = got if len(got) <= 60 else got[:57] + "..."
        if is_secret_name(where):
            got = "a hidden value"  # a key or password never reaches a log or a terminal
        parts.append(f"{where or 'value'}: {message} (got {got})")
    return "; ".join(parts) or "invalid value"


def error_body(code: str, detail: str) -> dict[str, str]:
    """The JSON error body every endpoint and stream message carries."""
    return {"error": code, "detail": detail}

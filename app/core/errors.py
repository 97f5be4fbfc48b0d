"""Errors a client can act on: each carries an HTTP status, a stable code and a detail."""

from __future__ import annotations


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
        return {"error": self.code, "detail": self.detail}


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

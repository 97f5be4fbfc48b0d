"""HTTP bodies to image bytes: raw image, multipart field ``file``, or JSON base64."""

from __future__ import annotations

import base64
import binascii
from collections.abc import AsyncGenerator

import orjson
from starlette.datastructures import Headers, UploadFile
from starlette.formparsers import MultiPartException, MultiPartParser
from starlette.requests import ClientDisconnect, Request

from app.core.errors import ImageError, MoheError, PayloadTooLarge, UnsupportedMediaType
from app.pipeline.decode import check_media_type, sniff_format

_CURL_DEFAULT = "application/x-www-form-urlencoded"


class ClientGone(MoheError):
    """The client disconnected before its upload was complete (never sent back: nobody listens)."""

    status = 499
    code = "client_disconnected"


async def read_limited(request: Request, limit_bytes: int) -> bytes:
    """The whole body, refused with 413 as soon as it passes ``limit_bytes``.

    A declared Content-Length over the limit is refused before reading anything; a chunked
    body is counted while it streams in, so an oversized upload is never buffered whole.
    """
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit_bytes:
        raise PayloadTooLarge(
            f"upload of {int(declared)} bytes is over the limit of {limit_bytes} bytes "
            "(MOHE_MAX_UPLOAD_MB)"
        )
    chunks: list[bytes] = []
    size = 0
    try:
        async for chunk in request.stream():
            size += len(chunk)
            if size > limit_bytes:
                raise PayloadTooLarge(
                    f"upload passed the limit of {limit_bytes} bytes (MOHE_MAX_UPLOAD_MB) "
                    "while streaming"
                )
            chunks.append(chunk)
    except ClientDisconnect as exc:
        raise ClientGone("client disconnected mid-upload") from exc
    return b"".join(chunks)


async def _replay(body: bytes) -> AsyncGenerator[bytes, None]:
    yield body


async def _from_multipart(headers: Headers, body: bytes) -> tuple[bytes, str | None]:
    parser = MultiPartParser(headers, _replay(body), max_files=4, max_fields=16)
    try:
        form = await parser.parse()
    except MultiPartException as exc:
        raise ImageError(f"malformed multipart body: {exc.message}", code="bad_multipart") from exc
    upload = form.get("file")
    if not isinstance(upload, UploadFile):
        raise ImageError(
            "multipart body has no file field named 'file'", code="bad_multipart"
        )
    try:
        data = await upload.read()
    finally:
        await form.close()
    return data, upload.content_type


def _from_json(body: bytes) -> bytes:
    try:
        payload = orjson.loads(body)
    except orjson.JSONDecodeError as exc:
        raise ImageError(f"body is not valid JSON: {exc}", code="invalid_json") from exc
    if not isinstance(payload, dict) or not isinstance(payload.get("image"), str):
        raise ImageError(
            'JSON body must be an object {"image": "<base64 image bytes>"}', code="invalid_json"
        )
    text = payload["image"]
    if text.startswith("data:") and "," in text:
        text = text.split(",", 1)[1]
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise ImageError(f"'image' is not valid base64: {exc}", code="invalid_base64") from exc


async def image_bytes(request: Request, limit_bytes: int) -> bytes:
    """The image bytes of an /estimate request, whichever of the three forms it came in."""
    content_type = request.headers.get("content-type", "")
    main_type = content_type.split(";", 1)[0].strip().lower()
    if main_type == "multipart/form-data":
        body = await read_limited(request, limit_bytes)
        data, part_type = await _from_multipart(request.headers, body)
        check_media_type(part_type)
        return data
    if main_type == "application/json":
        return _from_json(await read_limited(request, limit_bytes))
    if main_type == _CURL_DEFAULT:
        # `curl --data-binary @frame.jpg` labels the file form-encoded unless told otherwise:
        # an image body under that label is taken, anything else is refused by name.
        body = await read_limited(request, limit_bytes)
        if sniff_format(body) is None:
            raise UnsupportedMediaType(
                f"content type {_CURL_DEFAULT!r} is not an image (curl --data-binary sends it "
                "by default): send the image with -H 'Content-Type: image/jpeg' (or its type)"
            )
        return body
    try:
        check_media_type(main_type)
    except UnsupportedMediaType as exc:
        raise UnsupportedMediaType(
            f"{exc.detail}; or multipart/form-data with a 'file' field, or "
            'application/json {"image": "<base64>"}'
        ) from exc
    return await read_limited(request, limit_bytes)

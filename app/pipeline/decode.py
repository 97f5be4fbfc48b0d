"""Bytes to pixels, with the size checked from the header before any pixel is allocated."""

from __future__ import annotations

import struct
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from app.core.errors import ImageError, PayloadTooLarge, UnsupportedMediaType

#: Media types /estimate accepts, by the format name the sniffer returns.
MEDIA_TYPES: dict[str, str] = {
    "image/jpeg": "jpeg",
    "image/jpg": "jpeg",
    "image/png": "png",
    "image/webp": "webp",
    "image/bmp": "bmp",
    "image/x-ms-bmp": "bmp",
}
#: Smallest frame side measured: one stride of the usual detectors; a smaller frame holds
#: nothing a detector could find, so it is refused rather than answered empty.
MIN_SIDE_PX = 32
#: Declared types that carry no format claim; the bytes are sniffed instead.
GENERIC_TYPES = frozenset({"application/octet-stream", ""})


@dataclass(frozen=True)
class Frame:
    """One decoded frame: ``bgr`` (H, W, 3) uint8, as OpenCV orders channels."""

    bgr: npt.NDArray[np.uint8]
    format: str

    @property
    def width(self) -> int:
        return int(self.bgr.shape[1])

    @property
    def height(self) -> int:
        return int(self.bgr.shape[0])


def sniff_format(data: bytes) -> str | None:
    """The container format from the magic bytes: jpeg, png, webp, bmp, or None."""
    if data[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "webp"
    if data[:2] == b"BM":
        return "bmp"
    return None


def _png_size(data: bytes) -> tuple[int, int]:
    if len(data) < 24 or data[12:16] != b"IHDR":
        raise ImageError("PNG header is truncated or has no IHDR chunk")
    width, height = struct.unpack(">II", data[16:24])
    return int(width), int(height)


def _jpeg_segments(data: bytes) -> tuple[tuple[int, int], int]:
    """((width, height), offset of the first start-of-scan) by walking the marker segments."""
    i, n = 2, len(data)
    size: tuple[int, int] | None = None
    while i + 4 <= n:
        if data[i] != 0xFF:
            raise ImageError(f"JPEG marker expected at byte {i}")
        marker = data[i + 1]
        if marker == 0xFF:
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if length < 2:
            raise ImageError(f"JPEG segment at byte {i} has invalid length {length}")
        # SOF0..SOF15 except DHT (C4), JPG (C8) and DAC (CC) carry the frame size.
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC) and i + 9 <= n:
            height, width = struct.unpack(">HH", data[i + 5 : i + 9])
            size = (int(width), int(height))
        if marker == 0xDA:
            if size is None:
                break
            return size, i
        i += 2 + length
    raise ImageError("JPEG is truncated before its frame header or first scan")


def _jpeg_size(data: bytes) -> tuple[int, int]:
    size, scan = _jpeg_segments(data)
    # Entropy-coded data never holds FF D9, so an end-of-image marker after the first scan
    # tells a complete file from a truncated one (which libjpeg would silently grey-fill).
    if data.find(b"\xff\xd9", scan) == -1:
        raise ImageError("JPEG is truncated: no end-of-image marker after its scan data")
    return size


def _webp_size(data: bytes) -> tuple[int, int]:
    chunk = data[12:16]
    if chunk == b"VP8X" and len(data) >= 30:
        width = 1 + int.from_bytes(data[24:27], "little")
        height = 1 + int.from_bytes(data[27:30], "little")
        return width, height
    if chunk == b"VP8L" and len(data) >= 25:
        bits = int.from_bytes(data[21:25], "little")
        return 1 + (bits & 0x3FFF), 1 + ((bits >> 14) & 0x3FFF)
    if chunk == b"VP8 " and len(data) >= 30:
        width, height = struct.unpack("<HH", data[26:30])
        return int(width & 0x3FFF), int(height & 0x3FFF)
    raise ImageError("WebP header is truncated or of an unknown kind")


def _bmp_size(data: bytes) -> tuple[int, int]:
    if len(data) < 26:
        raise ImageError("BMP header is truncated")
    width, height = struct.unpack("<ii", data[18:26])
    return abs(int(width)), abs(int(height))


_SIZE_READERS = {"png": _png_size, "jpeg": _jpeg_size, "webp": _webp_size, "bmp": _bmp_size}


def header_size(data: bytes, fmt: str) -> tuple[int, int]:
    """(width, height) in pixels as the header claims, without decoding."""
    return _SIZE_READERS[fmt](data)


def check_media_type(content_type: str | None) -> str | None:
    """The format a declared ``Content-Type`` names; None for generic types.

    Raises UnsupportedMediaType for any other type (text/plain, image/gif, …).
    """
    declared = (content_type or "").split(";", 1)[0].strip().lower()
    if declared in GENERIC_TYPES:
        return None
    if declared in MEDIA_TYPES:
        return MEDIA_TYPES[declared]
    allowed = ", ".join(sorted(set(MEDIA_TYPES) - {"image/jpg", "image/x-ms-bmp"}))
    raise UnsupportedMediaType(f"content type {declared!r} is not supported; send one of {allowed}")


def decode_image(data: bytes, *, max_pixels: int) -> Frame:
    """Decode JPEG/PNG/WebP/BMP bytes to a BGR frame.

    The header's width × height is checked against ``max_pixels`` before decoding, so a
    decompression bomb never allocates its pixels. Raises ImageError (400) for empty,
    unknown, corrupt or truncated data and PayloadTooLarge (413) over the pixel limit.
    """
    if not data:
        raise ImageError("empty body: send the image bytes", code="empty_body")
    fmt = sniff_format(data)
    if fmt is None:
        raise ImageError("the bytes are not a JPEG, PNG, WebP or BMP image", code="not_an_image")
    width, height = header_size(data, fmt)
    if width <= 0 or height <= 0:
        raise ImageError(f"{fmt} header declares a zero-sized image ({width}×{height})")
    if width < MIN_SIDE_PX or height < MIN_SIDE_PX:
        raise ImageError(
            f"image is {width}×{height} px; frames must be at least {MIN_SIDE_PX} px on each side",
            code="image_too_small", status=422,
        )
    if width * height > max_pixels:
        raise PayloadTooLarge(
            f"image is {width}×{height} = {width * height} pixels; the limit is {max_pixels}",
            code="too_many_pixels",
        )
    bgr = _decode_jpeg(data) if fmt == "jpeg" else _decode_other(data)
    if bgr is None or bgr.size == 0:
        raise ImageError(f"the {fmt} image is corrupt or truncated and could not be decoded")
    if bgr.shape[1] != width or bgr.shape[0] != height:
        raise ImageError(
            f"{fmt} decoded to {bgr.shape[1]}×{bgr.shape[0]}, not the {width}×{height} "
            "its header declares"
        )
    return Frame(bgr=bgr, format=fmt)


def _decode_jpeg(data: bytes) -> npt.NDArray[np.uint8]:
    """JPEG -> BGR with libjpeg-turbo through simplejpeg: measured 5.7 against 10.8 ms for
    1920x1080 with cv2.imdecode, the same pixels; ``strict`` refuses what libjpeg only
    warns about (a corrupt scan that OpenCV grey-fills and returns)."""
    import simplejpeg

    try:
        bgr: npt.NDArray[np.uint8] = simplejpeg.decode_jpeg(data, colorspace="BGR", strict=True)
    except ValueError as exc:
        raise ImageError(f"the jpeg image is corrupt or truncated and could not be decoded: "
                         f"{exc}") from exc
    return bgr


def _decode_other(data: bytes) -> npt.NDArray[np.uint8] | None:
    """PNG, WebP, BMP -> BGR with OpenCV; None when it cannot decode them."""
    buf = np.frombuffer(data, dtype=np.uint8)
    bgr: npt.NDArray[np.uint8] | None = cv2.imdecode(buf, cv2.IMREAD_COLOR)  # type: ignore[assignment]
    return bgr


"""Bytes to pixels, with the size checked from the header before any pixel is allocated."""

from __future__ import annotations

import math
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
    """One decoded frame: ``bgr`` (H, W, 3) uint8, as OpenCV orders channels.

    scale: decoded px per stored px, 1.0 unless a JPEG was decoded at reduced size
    (``decode_image(..., reduce_to=...)``: M/8 with libjpeg's DCT scaling).
    """

    bgr: npt.NDArray[np.uint8]
    format: str
    scale: float = 1.0
    #: (width, height) px the image has as stored; set by a reduced decode.
    stored_size: tuple[int, int] | None = None

    @property
    def reduced(self) -> tuple[float, int, int] | None:
        """(scale, stored width, stored height) of a reduced decode, else None."""
        if self.stored_size is None:
            return None
        return self.scale, *self.stored_size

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


#: Marker segments (JPEG) or chunks (PNG, WebP) read before the image data: real files have
#: a dozen; a file built of thousands of empty ones must not keep a thread walking them.
MAX_HEADER_SEGMENTS = 256
#: EXIF orientation values (TIFF tag 0x0112) and what each asks a viewer to do.
ORIENTATIONS = {
    1: "as stored", 2: "mirrored", 3: "rotated 180°", 4: "flipped vertically",
    5: "mirrored and rotated 90° counter-clockwise", 6: "rotated 90° clockwise",
    7: "mirrored and rotated 90° clockwise", 8: "rotated 90° counter-clockwise",
}


@dataclass(frozen=True)
class ImageHeader:
    """What an encoded image says about itself before any pixel is decoded.

    width, height: the stored pixel grid (px); orientation: its EXIF orientation tag
    (1..8), None when the file carries none.
    """

    format: str
    width: int
    height: int
    orientation: int | None = None


def tiff_orientation(tiff: bytes) -> int | None:
    """The orientation tag (0x0112) of IFD0 of a TIFF/EXIF block, None if absent or unreadable."""
    if len(tiff) < 8 or tiff[:2] not in (b"II", b"MM"):
        return None
    order = "<" if tiff[:2] == b"II" else ">"
    (ifd,) = struct.unpack(order + "I", tiff[4:8])
    if ifd + 2 > len(tiff):
        return None
    (count,) = struct.unpack(order + "H", tiff[ifd : ifd + 2])
    for k in range(min(count, MAX_HEADER_SEGMENTS)):
        at = ifd + 2 + 12 * k
        if at + 12 > len(tiff):
            return None
        tag, kind = struct.unpack(order + "HH", tiff[at : at + 4])
        if tag == 0x0112 and kind == 3:  # SHORT
            (value,) = struct.unpack(order + "H", tiff[at + 8 : at + 10])
            return int(value)
    return None


def _png_header(data: bytes) -> ImageHeader:
    if len(data) < 24 or data[12:16] != b"IHDR":
        raise ImageError("PNG header is truncated or has no IHDR chunk")
    width, height = struct.unpack(">II", data[16:24])
    orientation = None
    at = 8
    for _ in range(MAX_HEADER_SEGMENTS):  # chunks up to the first IDAT: eXIf comes before
        if at + 8 > len(data):
            break
        (length,) = struct.unpack(">I", data[at : at + 4])
        kind = data[at + 4 : at + 8]
        if kind == b"eXIf":
            orientation = tiff_orientation(data[at + 8 : at + 8 + length])
        if kind in (b"IDAT", b"IEND"):
            break
        at += 12 + length
    return ImageHeader("png", int(width), int(height), orientation)


def _jpeg_segments(data: bytes) -> tuple[tuple[int, int], int, int | None]:
    """((width, height), offset of the first start-of-scan, EXIF orientation) by walking the
    marker segments; at most MAX_HEADER_SEGMENTS of them."""
    i, n = 2, len(data)
    size: tuple[int, int] | None = None
    orientation: int | None = None
    segments = 0
    while i + 4 <= n:
        segments += 1
        if segments > MAX_HEADER_SEGMENTS:
            raise ImageError(
                f"JPEG has more than {MAX_HEADER_SEGMENTS} marker segments before its first scan"
            )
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
        if marker == 0xE1 and data[i + 4 : i + 10] == b"Exif\x00\x00":
            orientation = tiff_orientation(data[i + 10 : i + 2 + length])
        if marker == 0xDA:
            if size is None:
                break
            return size, i, orientation
        i += 2 + length
    raise ImageError("JPEG is truncated before its frame header or first scan")


def _jpeg_header(data: bytes) -> ImageHeader:
    (width, height), _, orientation = _jpeg_segments(data)
    return ImageHeader("jpeg", width, height, orientation)


def _check_jpeg_complete(data: bytes) -> None:
    _, scan, _ = _jpeg_segments(data)
    # Entropy-coded data never holds FF D9, so an end-of-image marker after the first scan
    # tells a complete file from a truncated one (which libjpeg would silently grey-fill).
    # Looked for from the end, where a complete file has it: 0.1 ms less than from the scan
    # for a 140 kB frame (the scan data is full of stuffed FF bytes).
    if data.rfind(b"\xff\xd9", scan) == -1:
        raise ImageError("JPEG is truncated: no end-of-image marker after its scan data")


def _webp_orientation(data: bytes) -> int | None:
    """The orientation in a WebP's EXIF chunk (RIFF chunks walked, at most a few hundred)."""
    at = 12
    for _ in range(MAX_HEADER_SEGMENTS):
        if at + 8 > len(data):
            return None
        kind = data[at : at + 4]
        (length,) = struct.unpack("<I", data[at + 4 : at + 8])
        if kind == b"EXIF":
            payload = data[at + 8 : at + 8 + length]
            return tiff_orientation(payload.removeprefix(b"Exif\x00\x00"))
        at += 8 + length + (length & 1)
    return None


def _webp_header(data: bytes) -> ImageHeader:
    chunk = data[12:16]
    if chunk == b"VP8X" and len(data) >= 30:
        width = 1 + int.from_bytes(data[24:27], "little")
        height = 1 + int.from_bytes(data[27:30], "little")
        has_exif = bool(data[20] & 0x08)
        return ImageHeader(
            "webp", width, height, _webp_orientation(data) if has_exif else None
        )
    if chunk == b"VP8L" and len(data) >= 25:
        bits = int.from_bytes(data[21:25], "little")
        return ImageHeader("webp", 1 + (bits & 0x3FFF), 1 + ((bits >> 14) & 0x3FFF))
    if chunk == b"VP8 " and len(data) >= 30:
        width, height = struct.unpack("<HH", data[26:30])
        return ImageHeader("webp", int(width & 0x3FFF), int(height & 0x3FFF))
    raise ImageError("WebP header is truncated or of an unknown kind")


#: BMP info header sizes: OS/2 1.x core (12, 16-bit sizes), OS/2 2.x (16, 64), Windows
#: BITMAPINFOHEADER and its V2..V5 extensions (40, 52, 56, 108, 124; 32-bit sizes).
_BMP_CORE_HEADER = 12
_BMP_INFO_HEADERS = frozenset({16, 40, 52, 56, 64, 108, 124})


def _bmp_header(data: bytes) -> ImageHeader:
    if len(data) < 18:
        raise ImageError("BMP header is truncated")
    (info_size,) = struct.unpack("<I", data[14:18])
    if info_size == _BMP_CORE_HEADER and len(data) >= 22:
        width, height = struct.unpack("<HH", data[18:22])
    elif info_size in _BMP_INFO_HEADERS and len(data) >= 26:
        width, height = struct.unpack("<ii", data[18:26])
    else:
        known = ", ".join(map(str, sorted(_BMP_INFO_HEADERS | {_BMP_CORE_HEADER})))
        raise ImageError(
            f"BMP info header of {info_size} bytes is truncated or unknown (known: {known})"
        )
    return ImageHeader("bmp", abs(int(width)), abs(int(height)))


_HEADER_READERS = {"png": _png_header, "jpeg": _jpeg_header, "webp": _webp_header,
                   "bmp": _bmp_header}


def read_header(data: bytes) -> ImageHeader:
    """Format, stored size and EXIF orientation from the first bytes, without decoding.

    Raises ImageError (400) for empty data, an unknown format or an unreadable header.
    """
    if not data:
        raise ImageError("empty body: send the image bytes", code="empty_body")
    fmt = sniff_format(data)
    if fmt is None:
        raise ImageError("the bytes are not a JPEG, PNG, WebP or BMP image", code="not_an_image")
    return _HEADER_READERS[fmt](data)


def header_size(data: bytes, fmt: str) -> tuple[int, int]:
    """(width, height) in pixels as the header claims, without decoding."""
    header = _HEADER_READERS[fmt](data)
    return header.width, header.height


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


def check_frame_size(header: ImageHeader, max_pixels: int) -> None:
    """Refuse a frame by the size its header declares: zero (400), under MIN_SIDE_PX a side
    (422 image_too_small), over ``max_pixels`` (413 too_many_pixels)."""
    fmt, width, height = header.format, header.width, header.height
    if width <= 0 or height <= 0:
        raise ImageError(f"{fmt} header declares a zero-sized image ({width}×{height})")
    if width < MIN_SIDE_PX or height < MIN_SIDE_PX:
        raise ImageError(
            f"image is {width}×{height} px; frames must be at least {MIN_SIDE_PX} px on each side",
            code="image_too_small", status=422,
        )
    if width * height > max_pixels:
        raise PayloadTooLarge(
            f"image is {width}×{height} = {width * height} pixels; the limit is "
            f"{max_pixels} (MOHE_MAX_PIXELS)",
            code="too_many_pixels",
        )


def decode_image(
    data: bytes, *, max_pixels: int, reduce_to: tuple[int, int] | None = None
) -> Frame:
    """Decode JPEG/PNG/WebP/BMP bytes to a BGR frame.

    The header's width × height is checked against ``max_pixels`` before decoding, so a
    decompression bomb never allocates its pixels. Raises ImageError (400) for empty,
    unknown, corrupt or truncated data and PayloadTooLarge (413) over the pixel limit.

    reduce_to: (width, height) px the caller needs at least; a JPEG is then decoded at the
    smallest M/8 of its size (libjpeg-turbo's DCT scaling) that still covers it, and
    ``Frame.scale`` says which. Other formats decode at full size.
    """
    header = read_header(data)
    check_frame_size(header, max_pixels)
    fmt, width, height = header.format, header.width, header.height
    if fmt == "jpeg":
        _check_jpeg_complete(data)
    # Pixels as stored, never turned by EXIF orientation: profiles describe the sensor's grid
    # (frames with an orientation tag are refused or measured as stored, see app.pipeline.admit).
    if fmt == "jpeg" and reduce_to is not None and (reduce_to[0] < width or reduce_to[1] < height):
        return _decode_jpeg_reduced(data, width, height, reduce_to)
    bgr = _decode_jpeg(data) if fmt == "jpeg" else _decode_other(data)
    if bgr is None or bgr.size == 0:
        raise ImageError(f"the {fmt} image is corrupt or truncated and could not be decoded")
    if bgr.shape[1] != width or bgr.shape[0] != height:
        raise ImageError(
            f"{fmt} decoded to {bgr.shape[1]}×{bgr.shape[0]}, not the {width}×{height} "
            "its header declares"
        )
    return Frame(bgr=bgr, format=fmt)


def _decode_jpeg(data: bytes, min_size: tuple[int, int] = (0, 0)) -> npt.NDArray[np.uint8]:
    """JPEG -> BGR with libjpeg-turbo through simplejpeg: measured 5.7 against 10.8 ms for
    1920x1080 with cv2.imdecode, the same pixels; ``strict`` refuses what libjpeg only
    warns about (a corrupt scan that OpenCV grey-fills and returns). ``min_size`` (w, h):
    decode at the smallest DCT scale at least that large (0, 0: full size)."""
    import simplejpeg

    try:
        bgr: npt.NDArray[np.uint8] = simplejpeg.decode_jpeg(
            data, colorspace="BGR", strict=True, min_width=min_size[0], min_height=min_size[1])
    except ValueError as exc:
        raise ImageError(f"the jpeg image is corrupt or truncated and could not be decoded: "
                         f"{exc}") from exc
    return bgr


def _decode_jpeg_reduced(
    data: bytes, width: int, height: int, reduce_to: tuple[int, int]
) -> Frame:
    """A JPEG decoded at M/8 of its ``width`` x ``height`` (M = 1..8, the smallest whose
    output covers ``reduce_to``). libjpeg turns each 8 x 8 block into M x M pixels, so
    decoded px = stored px x M/8 in edge coordinates (the last, partial block rounded up)."""
    bgr = _decode_jpeg(data, (min(reduce_to[0], width), min(reduce_to[1], height)))
    h, w = bgr.shape[:2]
    for m in range(1, 9):
        if (w, h) == (math.ceil(width * m / 8), math.ceil(height * m / 8)):
            return Frame(bgr=bgr, format="jpeg", scale=m / 8, stored_size=(width, height))
    raise ImageError(
        f"jpeg decoded to {w}×{h}, which is no DCT scale of the {width}×{height} its header "
        "declares"
    )


def _decode_other(data: bytes) -> npt.NDArray[np.uint8] | None:
    """PNG, WebP, BMP -> BGR with OpenCV (EXIF orientation ignored); None when it cannot
    decode them."""
    buf = np.frombuffer(data, dtype=np.uint8)
    flags = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION
    bgr: npt.NDArray[np.uint8] | None = cv2.imdecode(buf, flags)  # type: ignore[assignment]
    return bgr


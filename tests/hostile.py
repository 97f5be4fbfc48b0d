"""Hostile payloads and raw-socket helpers shared by the hostile suites (tests/api/test_hostile*).

Each builder makes the smallest bytes that carry one claim: a header declaring a size, an
EXIF orientation tag, an OS/2 BMP header. Nothing here talks to a server except the raw
socket helpers, which speak bytes so a test can send what no well-behaved client would.
"""

from __future__ import annotations

import json
import re
import socket
import struct
import time
import zlib
from typing import Any

import httpx
import numpy as np
import numpy.typing as npt


def _png_chunk(kind: bytes, payload: bytes) -> bytes:
    crc = zlib.crc32(kind + payload) & 0xFFFFFFFF
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", crc)


def png_claiming(width: int, height: int) -> bytes:
    """A PNG whose IHDR claims ``width`` × ``height`` with one tiny IDAT: a decompression bomb
    as far as the header goes."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr)
        + _png_chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + _png_chunk(b"IEND", b"")
    )


def jpeg_claiming(width: int, height: int) -> bytes:
    """SOI, an SOF0 frame header claiming ``width`` × ``height``, one scan, EOI."""
    sof = b"\xff\xc0" + struct.pack(">HBHHB", 11, 8, height, width, 1) + b"\x01\x11\x00"
    sos = b"\xff\xda" + struct.pack(">HB", 8, 1) + b"\x01\x00\x00\x3f\x00"
    return b"\xff\xd8" + sof + sos + b"\x00" * 32 + b"\xff\xd9"


def bmp_claiming(width: int, height: int) -> bytes:
    """A BMP file header + BITMAPINFOHEADER claiming ``width`` × ``height``, no pixels."""
    info = struct.pack("<IiiHHIIiiII", 40, width, height, 1, 24, 0, 0, 2835, 2835, 0, 0)
    return b"BM" + struct.pack("<IHHI", 54 + 16, 0, 0, 54) + info + b"\x00" * 16


def webp_claiming(width: int, height: int) -> bytes:
    """A RIFF/WEBP VP8X header claiming ``width`` × ``height`` (24-bit minus-one fields)."""
    vp8x = b"\x00\x00\x00\x00" + (width - 1).to_bytes(3, "little") + (height - 1).to_bytes(
        3, "little"
    )
    body = b"WEBP" + b"VP8X" + struct.pack("<I", len(vp8x)) + vp8x
    return b"RIFF" + struct.pack("<I", len(body)) + body



def tiff_with_orientation(orientation: int) -> bytes:
    """A little-endian TIFF block whose IFD0 holds one entry: Orientation (0x0112) SHORT."""
    entry = struct.pack("<HHIH2x", 0x0112, 3, 1, orientation)
    return b"II*\x00" + struct.pack("<I", 8) + struct.pack("<H", 1) + entry + b"\x00" * 4


def jpeg_with_orientation(jpeg: bytes, orientation: int) -> bytes:
    """``jpeg`` with an APP1 Exif segment carrying ``orientation`` right after its SOI."""
    payload = b"Exif\x00\x00" + tiff_with_orientation(orientation)
    app1 = b"\xff\xe1" + struct.pack(">H", 2 + len(payload)) + payload
    return jpeg[:2] + app1 + jpeg[2:]


def png_with_orientation(png: bytes, orientation: int) -> bytes:
    """``png`` with an eXIf chunk carrying ``orientation`` right after its IHDR."""
    end_of_ihdr = 8 + 12 + 13
    chunk = _png_chunk(b"eXIf", tiff_with_orientation(orientation))
    return png[:end_of_ihdr] + chunk + png[end_of_ihdr:]


def bmp_core(bgr: npt.NDArray[np.uint8]) -> bytes:
    """An OS/2 1.x BMP (12-byte BITMAPCOREHEADER, 16-bit sizes), 24-bit, bottom-up."""
    height, width = bgr.shape[:2]
    row = (width * 3 + 3) // 4 * 4
    pad = b"\x00" * (row - width * 3)
    pixels = b"".join(bgr[y].tobytes() + pad for y in range(height - 1, -1, -1))
    header = struct.pack("<IHHHH", 12, width, height, 1, 24)
    return b"BM" + struct.pack("<IHHI", 26 + len(pixels), 0, 0, 26) + header + pixels


def raw_connect(url: str, timeout_s: float = 10.0, source: str = "127.0.0.1") -> socket.socket:
    """A plain TCP connection to the server at ``url``, from ``source`` (any 127.x address
    reaches a loopback server, so tests can be several clients)."""
    parsed = httpx.URL(url)
    assert parsed.port is not None
    return socket.create_connection((parsed.host, parsed.port), timeout=timeout_s,
                                    source_address=(source, 0))


def read_reply(sock: socket.socket, timeout_s: float = 10.0) -> tuple[int, dict[str, str], bytes]:
    """(status, lower-case headers, body) of one HTTP response read from ``sock``; reads
    until the connection closes or Content-Length bytes of body arrived."""
    sock.settimeout(timeout_s)
    data = b""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        head, sep, rest = data.partition(b"\r\n\r\n")
        if sep:
            length = re.search(rb"(?im)^content-length:\s*(\d+)", head)
            if length and len(rest) >= int(length.group(1)):
                break
        try:
            chunk = sock.recv(65536)
        except (ConnectionResetError, TimeoutError):
            break
        if not chunk:
            break
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    assert lines and lines[0].startswith("HTTP/1.1 "), data[:200]
    headers = {}
    for line in lines[1:]:
        name, _, value = line.partition(":")
        headers[name.strip().lower()] = value.strip()
    return int(lines[0].split()[1]), headers, body


def json_reply(sock: socket.socket, timeout_s: float = 10.0) -> tuple[int, dict[str, Any]]:
    """(status, JSON body) of one response; asserts the body is the service's error JSON."""
    status, headers, body = read_reply(sock, timeout_s)
    assert headers.get("content-type", "").startswith("application/json"), (status, headers, body)
    payload: dict[str, Any] = json.loads(body)
    assert set(payload) == {"error", "detail"} and payload["detail"], payload
    return status, payload

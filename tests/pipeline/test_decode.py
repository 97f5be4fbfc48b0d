"""Decoding: formats, header-size checks before decoding, clear errors for bad bytes."""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import pytest

from app.core.errors import ImageError, PayloadTooLarge, UnsupportedMediaType
from app.pipeline.decode import check_media_type, decode_image, header_size, sniff_format


def _png_header_only(width: int, height: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    return (
        b"\x89PNG\r\n\x1a\n" + struct.pack(">I", len(ihdr)) + chunk
        + struct.pack(">I", zlib.crc32(chunk) & 0xFFFFFFFF)
    )


@pytest.fixture(scope="module")
def photo() -> np.ndarray:
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.integers(0, 255, (120, 200, 3), dtype=np.uint8), (5, 5), 0)
    return img


@pytest.mark.parametrize("ext,fmt", [(".jpg", "jpeg"), (".png", "png"), (".webp", "webp"),
                                     (".bmp", "bmp")])
def test_each_format_decodes_with_its_header_size(photo: np.ndarray, ext: str, fmt: str) -> None:
    data = cv2.imencode(ext, photo)[1].tobytes()
    assert sniff_format(data) == fmt
    assert header_size(data, fmt) == (200, 120)
    frame = decode_image(data, max_pixels=10**6)
    assert (frame.width, frame.height, frame.format) == (200, 120, fmt)


@pytest.mark.parametrize("ext", [".jpg", ".png", ".webp", ".bmp"])
def test_truncated_images_are_refused(photo: np.ndarray, ext: str) -> None:
    data = cv2.imencode(ext, photo)[1].tobytes()
    with pytest.raises(ImageError):
        decode_image(data[: len(data) // 2], max_pixels=10**6)


def test_decompression_bomb_refused_from_header_alone() -> None:
    data = _png_header_only(100_000, 100_000)
    with pytest.raises(PayloadTooLarge, match="100000×100000"):
        decode_image(data, max_pixels=50_000_000)


def test_zero_sized_header_refused() -> None:
    with pytest.raises(ImageError, match="zero-sized"):
        decode_image(_png_header_only(0, 10), max_pixels=10**6)


@pytest.mark.parametrize("data,code", [(b"", "empty_body"), (b"hello world", "not_an_image"),
                                       (b"GIF89a\x01\x00", "not_an_image")])
def test_not_images(data: bytes, code: str) -> None:
    with pytest.raises(ImageError) as info:
        decode_image(data, max_pixels=10**6)
    assert info.value.code == code


@pytest.mark.parametrize("shape", [(1, 1), (31, 640), (480, 31)])
def test_frames_under_32_px_a_side_are_refused(shape: tuple[int, int]) -> None:
    data = cv2.imencode(".png", np.zeros((*shape, 3), np.uint8))[1].tobytes()
    with pytest.raises(ImageError) as info:
        decode_image(data, max_pixels=10**6)
    assert info.value.status == 422 and info.value.code == "image_too_small"
    assert f"{shape[1]}×{shape[0]}" in info.value.detail


def test_smallest_frame_decodes() -> None:
    data = cv2.imencode(".png", np.zeros((32, 32, 3), np.uint8))[1].tobytes()
    assert decode_image(data, max_pixels=10**6).width == 32


@pytest.mark.parametrize("declared,fmt", [("image/jpeg", "jpeg"), ("image/png; q=1", "png"),
                                          ("application/octet-stream", None), (None, None)])
def test_media_types_taken(declared: str | None, fmt: str | None) -> None:
    assert check_media_type(declared) == fmt


@pytest.mark.parametrize("declared", ["text/plain", "image/gif", "video/mp4"])
def test_media_types_refused(declared: str) -> None:
    with pytest.raises(UnsupportedMediaType, match="image/jpeg"):
        check_media_type(declared)

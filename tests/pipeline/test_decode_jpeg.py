"""JPEG through simplejpeg: OpenCV's pixels, and a corrupt scan refused instead of grey-filled."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from app.core.errors import ImageError
from app.pipeline.decode import decode_image


@pytest.fixture(scope="module")
def photo() -> np.ndarray:
    rng = np.random.default_rng(1)
    return cv2.GaussianBlur(rng.integers(0, 255, (240, 320, 3), dtype=np.uint8), (7, 7), 0)


def test_jpeg_pixels_are_opencvs(photo: np.ndarray) -> None:
    data = cv2.imencode(".jpg", photo, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
    expected = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    frame = decode_image(data, max_pixels=10**6)
    assert frame.bgr.dtype == np.uint8 and frame.bgr.shape == (240, 320, 3)
    assert np.array_equal(frame.bgr, expected)


@pytest.mark.parametrize("damage", ["zeroed_run", "restart_marker"])
def test_corrupt_scan_is_refused_though_opencv_returns_pixels(
    photo: np.ndarray, damage: str
) -> None:
    data = bytearray(cv2.imencode(".jpg", photo)[1].tobytes())
    middle = len(data) // 2
    if damage == "zeroed_run":
        data[middle : middle + 400] = bytes(400)
    else:  # a marker in the middle of the entropy-coded data
        data[middle : middle + 2] = b"\xff\xd3"
    corrupt = bytes(data)
    assert corrupt.endswith(b"\xff\xd9")  # complete by the header checks
    # The premise: OpenCV decodes this to a full-size (partly grey) frame without error.
    opencv = cv2.imdecode(np.frombuffer(corrupt, np.uint8), cv2.IMREAD_COLOR)
    assert opencv is not None and opencv.shape == (240, 320, 3)
    with pytest.raises(ImageError, match="jpeg image is corrupt") as info:
        decode_image(corrupt, max_pixels=10**6)
    assert info.value.status == 400


def test_png_still_decodes_through_opencv(photo: np.ndarray) -> None:
    data = cv2.imencode(".png", photo)[1].tobytes()
    assert np.array_equal(decode_image(data, max_pixels=10**6).bgr, photo)

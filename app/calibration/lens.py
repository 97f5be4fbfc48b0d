"""Intrinsics without a chessboard: K from a field of view or a lens and sensor size.

A pinhole camera with square pixels and the principal point at the image centre:

    f_px = (width_px / 2) / tan(hfov / 2)            from the horizontal field of view
    f_px = focal_mm · width_px / sensor_width_mm     from the lens and the sensor width

    K = [[f_px, 0, (width_px − 1) / 2], [0, f_px, (height_px − 1) / 2], [0, 0, 1]]

(pixel centres at integers, as OpenCV). Both formulas assume the whole sensor width is
imaged at ``width_px`` (no crop); the datasheet field of view of a camera that crops its
sensor for a video mode is the one to use.
"""

from __future__ import annotations

import math

import numpy as np

from app.core.types import F64


def focal_px_from_hfov(hfov_deg: float, width_px: int) -> float:
    """Focal length in pixels of a camera whose ``width_px`` columns span ``hfov_deg``."""
    if not (math.isfinite(hfov_deg) and 0.0 < hfov_deg < 180.0):
        raise ValueError(f"--hfov-deg must lie in (0, 180) degrees, got {hfov_deg}")
    if width_px <= 0:
        raise ValueError(f"image width must be > 0 px, got {width_px}")
    return 0.5 * width_px / math.tan(math.radians(hfov_deg) / 2.0)


def focal_px_from_mm(focal_mm: float, sensor_width_mm: float, width_px: int) -> float:
    """Focal length in pixels from the lens focal length and the sensor's width, both mm."""
    for name, value in (("--focal-mm", focal_mm), ("--sensor-width-mm", sensor_width_mm)):
        if not (math.isfinite(value) and value > 0.0):
            raise ValueError(f"{name} must be a positive number of millimetres, got {value}")
    if width_px <= 0:
        raise ValueError(f"image width must be > 0 px, got {width_px}")
    return focal_mm * width_px / sensor_width_mm


def centred_k(focal_px: float, image_size: tuple[int, int]) -> F64:
    """(3, 3) K with square pixels and the principal point at the centre of a (w, h) image."""
    if not (math.isfinite(focal_px) and focal_px > 0.0):
        raise ValueError(f"focal length must be > 0 px, got {focal_px}")
    w, h = image_size
    return np.array(
        [[focal_px, 0.0, 0.5 * (w - 1)], [0.0, focal_px, 0.5 * (h - 1)], [0.0, 0.0, 1.0]]
    )


def parse_image_size(text: str) -> tuple[int, int]:
    """``"1920x1080"`` -> (1920, 1080); ValueError naming the expected form otherwise."""
    try:
        w, h = (int(v) for v in text.lower().replace("×", "x").split("x"))
    except ValueError as exc:
        raise ValueError(f"--image-size: expected WIDTHxHEIGHT in pixels, got {text!r}") from exc
    if w <= 0 or h <= 0:
        raise ValueError(f"--image-size: width and height must be > 0, got {text!r}")
    return w, h

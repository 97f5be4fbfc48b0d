"""Intrinsics from chessboard images or a video (OpenCV's calibrateCamera, plumb_bob model)."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from app.calibration.errors import CalibrationError
from app.calibration.progress import progress_bar
from app.core.types import F64, U8

VIDEO_SUFFIXES = frozenset({".mp4", ".mov", ".avi", ".mkv", ".m4v", ".webm"})
MIN_VIEWS = 10
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-4)


@dataclass(frozen=True, eq=False)
class IntrinsicsCalibration:
    """K (3, 3) px; coefficients (5,) plumb_bob k1 k2 p1 p2 k3; image_size (w, h);
    rms_px: RMS reprojection error over all corners; views_used of views_seen frames."""

    K: F64
    coefficients: F64
    image_size: tuple[int, int]
    rms_px: float
    views_used: int
    views_seen: int


def board_points(pattern: tuple[int, int], square_m: float) -> npt.NDArray[np.float32]:
    """(cols·rows, 3) inner-corner positions on the board plane (z = 0), metres, in the
    order findChessboardCorners reports them (row by row)."""
    cols, rows = pattern
    grid = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square_m
    return np.column_stack([grid, np.zeros(len(grid))]).astype(np.float32)


def find_corners(image: U8, pattern: tuple[int, int]) -> npt.NDArray[np.float32] | None:
    """Inner corners (cols·rows, 2) of the board refined to sub-pixel, or None if not seen.

    image: (H, W) grey or (H, W, 3) BGR uint8.
    """
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(gray, pattern, flags=flags)
    if not found:
        return None
    refined = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), _SUBPIX_CRITERIA)
    return np.asarray(refined, dtype=np.float32).reshape(-1, 2)


def count_frames(sources: Sequence[Path], every: int) -> int | None:
    """How many frames `iter_frames` will yield, or None when a video does not say."""
    total = 0
    for src in sources:
        if src.suffix.lower() in VIDEO_SUFFIXES:
            cap = cv2.VideoCapture(str(src))
            n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            cap.release()
            if n <= 0:
                return None
            total += (n + every - 1) // every
        else:
            total += 1
    return total


def iter_frames(sources: Sequence[Path], every: int = 1) -> Iterator[tuple[str, U8]]:
    """(name, BGR image) for each image file, and every ``every``-th frame of each video."""
    for src in sources:
        if src.suffix.lower() in VIDEO_SUFFIXES:
            cap = cv2.VideoCapture(str(src))
            if not cap.isOpened():
                raise CalibrationError(f"{src}: cannot open the video")
            index = 0
            try:
                while True:
                    ok, frame = cap.read()
                    if not ok:
                        break
                    if index % every == 0:
                        yield f"{src}#{index}", np.asarray(frame, dtype=np.uint8)
                    index += 1
            finally:
                cap.release()
        else:
            image = cv2.imread(str(src), cv2.IMREAD_COLOR)
            if image is None:
                raise CalibrationError(f"{src}: not an image OpenCV can read")
            yield str(src), np.asarray(image, dtype=np.uint8)


def calibrate_from_corners(
    corners: Sequence[npt.NDArray[np.float32]],
    pattern: tuple[int, int],
    square_m: float,
    image_size: tuple[int, int],
    *,
    min_views: int = MIN_VIEWS,
    views_seen: int | None = None,
) -> IntrinsicsCalibration:
    """cv2.calibrateCamera on detected corners ((cols·rows, 2) each), plumb_bob model."""
    if len(corners) < min_views:
        seen = len(corners) if views_seen is None else views_seen
        raise CalibrationError(
            f"only {len(corners)} of {seen} frames show the whole {pattern[0]}x{pattern[1]} "
            f"board; need at least {min_views}. Take more views (tilted, near the corners) "
            "or check --pattern (inner corners, columns x rows)"
        )
    obj = board_points(pattern, square_m)
    rms, K, dist, _, _ = cv2.calibrateCamera(
        [obj] * len(corners), [c.reshape(-1, 1, 2) for c in corners], image_size, None, None
    )
    return IntrinsicsCalibration(
        K=np.asarray(K, dtype=np.float64),
        coefficients=np.asarray(dist, dtype=np.float64).reshape(-1)[:5],
        image_size=image_size,
        rms_px=float(rms),
        views_used=len(corners),
        views_seen=len(corners) if views_seen is None else views_seen,
    )


def calibrate_chessboard(
    sources: Sequence[Path],
    *,
    pattern: tuple[int, int] = (9, 6),
    square_m: float = 0.025,
    every: int = 1,
    min_views: int = MIN_VIEWS,
    progress: bool = True,
) -> IntrinsicsCalibration:
    """Find the board in every frame of ``sources`` (images and/or videos) and calibrate.

    All frames must have one size. Raises CalibrationError below ``min_views`` usable views.
    """
    if every < 1:
        raise CalibrationError(f"--every must be >= 1, got {every}")
    found: list[npt.NDArray[np.float32]] = []
    size: tuple[int, int] | None = None
    seen = 0
    with progress_bar(count_frames(sources, every), "frames", enabled=progress) as bar:
        for name, image in iter_frames(sources, every):
            h, w = image.shape[:2]
            if size is None:
                size = (w, h)
            elif size != (w, h):
                raise CalibrationError(
                    f"{name}: {w}x{h}, but earlier frames are {size[0]}x{size[1]}"
                )
            seen += 1
            corners = find_corners(image, pattern)
            if corners is not None:
                found.append(corners)
            bar.update()
    if size is None:
        raise CalibrationError("no frames to calibrate from")
    return calibrate_from_corners(found, pattern, square_m, size, min_views=min_views,
                                  views_seen=seen)

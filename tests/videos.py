"""Videos made at test time (never committed): the scene camera's walking person, and the
KITTI tracking sequence played as a video."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt
from scenes import render_person, scene_profile
from support import KITTI


def write_video(path: Path, frames: Sequence[npt.NDArray[np.uint8]], fps: float) -> Path:
    """Write BGR frames (H, W, 3) as an MPEG-4 Part 2 file (OpenCV's bundled FFmpeg)."""
    height, width = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), fps, (width, height))
    assert writer.isOpened(), f"cannot write {path}"
    for frame in frames:
        writer.write(frame)
    writer.release()
    return path


def walking_person_frames(count: int = 12) -> list[npt.NDArray[np.uint8]]:
    """The scene camera with a 1.75 m person walking from 10 m to 7 m ahead."""
    profile = scene_profile()
    return [render_person(profile, distance_m=d, height_m=1.75)
            for d in np.linspace(10.0, 7.0, count)]


def kitti_frames(seq: str = "0001") -> list[npt.NDArray[np.uint8]]:
    """The dev tracking sequence's left colour images, in order."""
    folder = KITTI / "tracking" / "image_02" / seq
    return [cv2.imread(str(p)) for p in sorted(folder.glob("*.png"))]

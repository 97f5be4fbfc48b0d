"""Videos made at test time (never committed): the scene camera's walking person, and the
KITTI tracking sequence played as a video."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import av
import cv2
import numpy as np
import numpy.typing as npt
from scenes import render_person, scene_profile
from support import KITTI

from app.camera.profile import CameraProfile


def write_video(path: Path, frames: Sequence[npt.NDArray[np.uint8]], fps: int) -> Path:
    """Write BGR frames (H, W, 3) as H.264 with PyAV's bundled FFmpeg; 4:4:4 chroma, so that
    odd sizes (KITTI's 1242×375) keep every row."""
    height, width = frames[0].shape[:2]
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv444p"
        stream.options = {"crf": "18", "preset": "veryfast"}
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="bgr24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def walking_person_frames(
    count: int = 12, profile: CameraProfile | None = None
) -> list[npt.NDArray[np.uint8]]:
    """The scene camera (or ``profile``'s) with a 1.75 m person walking from 10 m to 7 m
    ahead."""
    profile = profile or scene_profile()
    return [render_person(profile, distance_m=d, height_m=1.75)
            for d in np.linspace(10.0, 7.0, count)]


def kitti_frames(seq: str = "0001") -> list[npt.NDArray[np.uint8]]:
    """The dev tracking sequence's left colour images, in order."""
    folder = KITTI / "tracking" / "image_02" / seq
    return [cv2.imread(str(p)) for p in sorted(folder.glob("*.png"))]

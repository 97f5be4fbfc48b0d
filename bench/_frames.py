"""The benchmark frame: a 1280x720 camera over textured ground with one person standing on it.

Content matters for the timings only through what the detector finds (candidates to decode,
boxes to suppress, one height to measure), so one person on a busy ground texture is enough;
the frame is rendered from the camera profile with the public geometry API, and is the same
on every run (fixed seed).
"""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt

from app.camera.profile import CameraProfile
from app.camera.scene import render_frame

__all__ = ["HEIGHT_PX", "WIDTH_PX", "bench_profile", "encode_jpeg", "render_frame"]

UInt8Image = npt.NDArray[np.uint8]

WIDTH_PX, HEIGHT_PX = 1280, 720


def bench_profile() -> CameraProfile:
    """A 1280x720 camera 1.5 m above flat ground, pitched 4 degrees down; people only."""
    return CameraProfile.model_validate({
        "id": "bench",
        "image_size": [WIDTH_PX, HEIGHT_PX],
        "intrinsics": {"fx": 1000.0, "fy": 1000.0, "cx": 640.0, "cy": 360.0},
        "distortion": {"model": "none", "coefficients": []},
        "ground": {"mount": {"height_m": 1.5, "pitch_deg": 4.0, "roll_deg": 0.0}},
        "classes": ["person"],
    })


def encode_jpeg(bgr: UInt8Image, quality: int = 90) -> bytes:
    """JPEG bytes of a BGR frame, at the quality a camera stream typically uses."""
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("OpenCV could not encode the benchmark frame as JPEG")
    return buf.tobytes()

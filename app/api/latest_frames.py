"""The newest frame of each camera, kept so the web UI can show it (raw or annotated).

A `MeasureService` listener: one measured frame per camera is held (the FrameResult with the
decoded frame it carries, no copy); JPEGs are encoded only when a page asks, and the ones
asked for are cached until the next frame arrives, so many open dashboards cost one encode
per frame and size.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import cv2
import numpy as np

from app.pipeline.annotate import draw_result, encode_jpeg, full_size
from app.pipeline.camera_registry import CameraEntry
from app.pipeline.estimate import FrameResult
from app.pipeline.frame_service import Measured


@dataclass
class _Kept:
    result: FrameResult
    number: int
    cache: dict[tuple[bool, int], bytes] = field(default_factory=dict)


class LatestFrames:
    """camera id -> its newest measured frame; ``number`` counts frames kept per camera."""

    def __init__(self) -> None:
        self._kept: dict[str, _Kept] = {}
        self._lock = threading.Lock()

    def __call__(self, entry: CameraEntry, measured: Measured) -> None:
        """The listener: keep this frame as the camera's newest (called on a worker thread)."""
        if measured.result.image_bgr is None:
            return  # measured from boxes alone: no picture to show
        with self._lock:
            before = self._kept.get(entry.id)
            number = before.number + 1 if before is not None else 1
            self._kept[entry.id] = _Kept(measured.result, number)

    def forget(self, camera: str) -> None:
        """Drop a camera's frame (its profile was removed or replaced)."""
        with self._lock:
            self._kept.pop(camera, None)

    def number(self, camera: str) -> int:
        """How many frames this camera has had kept; 0 when none."""
        kept = self._kept.get(camera)
        return kept.number if kept is not None else 0

    def jpeg(self, camera: str, *, annotated: bool, width: int = 0) -> tuple[bytes, int] | None:
        """The newest frame as JPEG and its number; None when the camera has none.

        annotated: boxes, foot–head lines and heights drawn (as ``/estimate?annotate=1``).
        width: resize to this many pixels wide (aspect kept); 0 or wider than the frame
        keeps the frame's size. Runs cv2 work: call it off the event loop.
        """
        kept = self._kept.get(camera)
        if kept is None:
            return None
        key = (annotated, width)
        cached = kept.cache.get(key)
        if cached is not None:
            return cached, kept.number
        frame = kept.result.image_bgr
        assert frame is not None
        # Fixed mode may have decoded the frame at reduced size: shown at the camera's size.
        image = draw_result(kept.result) if annotated else full_size(frame, kept.result)
        h, w = image.shape[:2]
        if 0 < width < w:
            size = (width, max(1, round(h * width / w)))
            image = np.asarray(cv2.resize(image, size, interpolation=cv2.INTER_AREA), np.uint8)
        data = encode_jpeg(image, quality=85)
        if len(kept.cache) >= 4:  # widths come from clients: bound what one frame holds
            kept.cache.clear()
        kept.cache[key] = data
        return data, kept.number

"""Draw a FrameResult on its frame, as the paper's figures do: box, foot–head line, height."""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt

from app.pipeline.estimate import FrameResult

_MEASURED = (60, 200, 60)
_UNMEASURED = (160, 160, 160)
_LINE = (0, 200, 255)


def draw_result(
    result: FrameResult, bgr: npt.NDArray[np.uint8] | None = None
) -> npt.NDArray[np.uint8]:
    """A copy of the frame (H, W, 3) with every object drawn and the camera's ROI outlined,
    both at this frame's scale. ``bgr`` defaults to the frame the result was measured on."""
    frame = result.image_bgr if bgr is None else bgr
    if frame is None:
        raise ValueError("draw_result needs the frame: this result carries none")
    canvas = frame.copy()
    roi = result.geometry.roi
    scale = max(canvas.shape[0], canvas.shape[1]) / 1280.0
    thick = max(1, round(2 * scale))
    font = max(0.4, 0.6 * scale)
    if roi is not None and len(roi) >= 3:
        cv2.polylines(canvas, [np.round(roi).astype(np.int32)], True, (255, 160, 0), thick)
    det, h = result.detections, result.heights
    labels = det.labels
    boxes = np.round(det.xyxy).astype(np.int32)
    feet = np.round(h.foot_px).astype(np.int32)
    heads = np.round(h.head_px).astype(np.int32)
    for i in range(len(det)):
        measured = bool(np.isfinite(h.height_m[i]))
        colour = _MEASURED if measured else _UNMEASURED
        x1, y1, x2, y2 = boxes[i].tolist()
        cv2.rectangle(canvas, (x1, y1), (x2, y2), colour, thick)
        if measured:
            cv2.line(canvas, tuple(feet[i].tolist()), tuple(heads[i].tolist()), _LINE, thick)
            text = f"{labels[i]} {h.height_m[i]:.2f} m"
        else:
            text = f"{labels[i]} ({h.reason[i] or 'n/a'})"
        (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, font, 1)
        top = max(y1 - th - base - 2, 0)
        cv2.rectangle(canvas, (x1, top), (x1 + tw + 4, top + th + base + 2), colour, -1)
        cv2.putText(
            canvas, text, (x1 + 2, top + th + 1), cv2.FONT_HERSHEY_SIMPLEX, font, (0, 0, 0), 1,
            cv2.LINE_AA,
        )
    return canvas


def encode_jpeg(bgr: npt.NDArray[np.uint8], quality: int = 90) -> bytes:
    """JPEG bytes of a BGR image."""
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return bytes(buf)

"""Draw a FrameResult on its frame, as the paper's figures do: box, foot–head line, height.

Readable with dozens of objects: labels never overlap each other. Each object's label
tries a few places around its box (above, inside the top, below, then the same at the
right edge); objects are placed most confident first, measured before unmeasured, and a
label with no free place is left out (its box is still drawn). Objects the plausibility
check flagged are drawn faint and unlabelled: visible as detections, not read as heights.
Objects without a height for a geometric reason (outside the ROI, …) get a grey box and
their class name alone; the reason is in the JSON. People measured from their keypoints
(people=keypoints) get a small red dot on the foot and on the head point used.
"""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt

from app.pipeline.estimate import FrameResult

_MEASURED = (60, 200, 60)
_UNMEASURED = (160, 160, 160)
_IMPLAUSIBLE = (128, 128, 128)  # mid grey: visible on sky and on asphalt
_LINE = (0, 200, 255)
_KEYPOINT = (0, 0, 255)  # red dots: the foot and head taken from a person's keypoints
# Weight of the faint overlay for implausible objects (0 invisible, 1 as solid as the rest).
_FAINT_ALPHA = 0.5
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def label_slots(
    box_xyxy: npt.NDArray[np.float64], label_wh: npt.NDArray[np.float64]
) -> npt.NDArray[np.float64]:
    """Candidate label rectangles for N boxes: (N, S, 4) x1 y1 x2 y2 px, in order of
    preference. box_xyxy: (N, 4) px; label_wh: (N, 2) label width and height px."""
    x1, y1, x2, y2 = (box_xyxy[:, i : i + 1] for i in range(4))
    w, h = label_wh[:, :1], label_wh[:, 1:]
    lefts = np.concatenate([x1, x1, x1, x2 - w, x2 - w, x2 - w], axis=1)
    tops = np.concatenate([y1 - h, y1, y2, y1 - h, y1, y2], axis=1)
    return np.stack([lefts, tops, lefts + w, tops + h], axis=2)


def place_labels(
    slots_xyxy: npt.NDArray[np.float64], order: npt.NDArray[np.int64], frame_wh: tuple[int, int]
) -> npt.NDArray[np.int64]:
    """Pick one slot per object so that no two chosen labels overlap.

    slots_xyxy: (N, S, 4) candidate rectangles px (see :func:`label_slots`); order: (N,)
    object indices, the first placed first; frame_wh: the frame's width and height, which
    a label must lie inside. Returns (N,) the chosen slot per object, -1 where none fits.
    """
    n = slots_xyxy.shape[0]
    width, height = frame_wh
    inside = (
        (slots_xyxy[..., 0] >= 0) & (slots_xyxy[..., 1] >= 0)
        & (slots_xyxy[..., 2] <= width) & (slots_xyxy[..., 3] <= height)
    )
    chosen = np.full(n, -1, np.int64)
    placed = np.zeros((0, 4))
    for i in order.tolist():
        cand = slots_xyxy[i]
        free = inside[i].copy()
        if placed.shape[0]:
            overlap = (
                (cand[:, None, 0] < placed[None, :, 2]) & (placed[None, :, 0] < cand[:, None, 2])
                & (cand[:, None, 1] < placed[None, :, 3]) & (placed[None, :, 1] < cand[:, None, 3])
            )
            free &= ~overlap.any(axis=1)
        if free.any():
            chosen[i] = int(np.argmax(free))
            placed = np.concatenate([placed, cand[chosen[i]][None]])
    return chosen
_TILE = (255, 0, 255)


def full_size(frame: npt.NDArray[np.uint8], result: FrameResult) -> npt.NDArray[np.uint8]:
    """A copy of ``frame`` at the result's width x height (resized when it was decoded at
    reduced size), on which frame px coordinates land where they belong."""
    if frame.shape[:2] == (result.height, result.width):
        return frame.copy()
    return np.asarray(cv2.resize(frame, (result.width, result.height),
                                 interpolation=cv2.INTER_LINEAR), np.uint8)


def draw_result(
    result: FrameResult, bgr: npt.NDArray[np.uint8] | None = None, *, tiles: bool = False
) -> npt.NDArray[np.uint8]:
    """A copy of the frame (H, W, 3) with every object drawn and the camera's ROI outlined,
    both at this frame's scale. ``bgr`` defaults to the frame the result was measured on.
    ``tiles``: also the detector's high-resolution inputs (``result.tiles_px``), dashed, with
    a caption saying what ran. A frame smaller than the result's (a JPEG decoded at reduced
    size for fixed mode) is first brought back to the result's width x height."""
    frame = result.image_bgr if bgr is None else bgr
    if frame is None:
        raise ValueError("draw_result needs the frame: this result carries none")
    canvas = full_size(frame, result)
    roi = result.geometry.roi
    height_px, width_px = canvas.shape[:2]
    scale = max(height_px, width_px) / 1280.0
    thick = max(1, round(2 * scale))
    font = max(0.4, 0.6 * scale)
    if tiles and result.tiles_px is not None:
        _draw_tiles(canvas, result.tiles_px, thick, font)
    if roi is not None and len(roi) >= 3:
        cv2.polylines(canvas, [np.round(roi).astype(np.int32)], True, (255, 160, 0), thick)
    objects = result.objects
    if len(objects) == 0:
        return canvas
    labels = objects.labels
    boxes = np.round(objects.xyxy).astype(np.int32)
    feet = np.round(np.nan_to_num(objects.foot_px)).astype(np.int32)
    heads = np.round(np.nan_to_num(objects.head_px)).astype(np.int32)
    plausible = result.plausible
    measured = np.isfinite(objects.height_m)

    faint = np.flatnonzero(~plausible)
    if faint.size:
        overlay = canvas.copy()
        for i in faint.tolist():
            x1, y1, x2, y2 = boxes[i].tolist()
            cv2.rectangle(overlay, (x1, y1), (x2, y2), _IMPLAUSIBLE, 1)
        canvas = np.asarray(
            cv2.addWeighted(overlay, _FAINT_ALPHA, canvas, 1.0 - _FAINT_ALPHA, 0.0), np.uint8
        )

    shown = np.flatnonzero(plausible)
    texts = [
        f"{labels[i]} {objects.height_m[i]:.2f} m" if measured[i] else labels[i]
        for i in shown.tolist()
    ]
    sizes = [cv2.getTextSize(t, _FONT, font, 1) for t in texts]
    label_wh = np.array([[tw + 4, th + base + 2] for (tw, th), base in sizes], np.float64)
    slots = label_slots(objects.xyxy[shown].astype(np.float64), label_wh.reshape(-1, 2))
    # Measured objects first, each group most confident first.
    order = np.lexsort((-objects.confidence[shown], ~measured[shown]))
    chosen = place_labels(slots, order.astype(np.int64), (width_px, height_px))

    for i in shown.tolist():
        colour = _MEASURED if measured[i] else _UNMEASURED
        x1, y1, x2, y2 = boxes[i].tolist()
        cv2.rectangle(canvas, (x1, y1), (x2, y2), colour, thick)
        if measured[i]:
            cv2.line(canvas, tuple(feet[i].tolist()), tuple(heads[i].tolist()), _LINE, thick)
    for k, i in enumerate(shown.tolist()):
        if chosen[k] < 0:
            continue
        colour = _MEASURED if measured[i] else _UNMEASURED
        lx1, ly1, lx2, ly2 = np.round(slots[k, chosen[k]]).astype(int).tolist()
        cv2.rectangle(canvas, (lx1, ly1), (lx2, ly2), colour, -1)
        base = sizes[k][1]
        cv2.putText(canvas, texts[k], (lx1 + 2, ly2 - base - 1), _FONT, font, (0, 0, 0), 1,
                    cv2.LINE_AA)
    if objects.keypoints_used is not None:  # last: a label above the box must not hide them
        radius = max(2, round(3 * scale))
        for i in np.flatnonzero(objects.keypoints_used & plausible).tolist():
            for point in (feet[i], heads[i]):
                cv2.circle(canvas, tuple(point.tolist()), radius, _KEYPOINT, -1, cv2.LINE_AA)
    return canvas


def _draw_tiles(
    canvas: npt.NDArray[np.uint8], tiles_px: npt.NDArray[np.int64], thick: int, font: float
) -> None:
    """Dashed rectangles of the high-resolution inputs, and one caption in the top left."""
    dash = 12 * thick
    for x0, y0, x1, y1 in np.asarray(tiles_px, np.int64).reshape(-1, 4).tolist():
        x1, y1 = x1 - 1, y1 - 1  # edge coordinates -> the last pixel inside
        for a, b in (((x0, y0), (x1, y0)), ((x1, y0), (x1, y1)), ((x1, y1), (x0, y1)),
                     ((x0, y1), (x0, y0))):
            length = max(abs(b[0] - a[0]), abs(b[1] - a[1]))
            for start in range(0, length, 2 * dash):
                t0, t1 = start / max(length, 1), min(start + dash, length) / max(length, 1)
                p0 = (round(a[0] + (b[0] - a[0]) * t0), round(a[1] + (b[1] - a[1]) * t0))
                p1 = (round(a[0] + (b[0] - a[0]) * t1), round(a[1] + (b[1] - a[1]) * t1))
                cv2.line(canvas, p0, p1, _TILE, thick)
    text = f"whole frame + {len(tiles_px)} high-resolution input(s)"
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, font, 1)
    cv2.rectangle(canvas, (0, 0), (tw + 8, th + base + 8), _TILE, -1)
    cv2.putText(canvas, text, (4, th + 4), cv2.FONT_HERSHEY_SIMPLEX, font, (0, 0, 0), 1,
                cv2.LINE_AA)


def encode_jpeg(bgr: npt.NDArray[np.uint8], quality: int = 90) -> bytes:
    """JPEG bytes of a BGR image."""
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return bytes(buf)

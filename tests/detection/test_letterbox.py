"""Letterbox placement and its exact inverse."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from app.detection.letterbox import PAD_VALUE, Placement, boxes_to_frame, place


def to_frame(p: Placement, xyxy: np.ndarray) -> np.ndarray:
    return boxes_to_frame(xyxy.astype(np.float32), [p], np.zeros(len(xyxy), np.int64))


def to_input(p: Placement, xyxy: np.ndarray) -> np.ndarray:
    """The forward placement, written out: (frame - origin) * scale + pad."""
    return (xyxy - np.tile(p.origin_px, 2)) * np.tile(p.scale, 2) + np.tile(p.pad_px, 2)


@pytest.mark.parametrize(("w", "h"), [(1242, 375), (1280, 720), (375, 1242), (300, 200)])
def test_round_trip_of_boxes(w: int, h: int) -> None:
    canvas = np.empty((640, 640, 3), np.uint8)
    p = place(np.zeros((h, w, 3), np.uint8), canvas)
    boxes = np.array([[0, 0, w, h], [10.5, 20.25, 100, 150]], np.float32)
    np.testing.assert_allclose(to_frame(p, to_input(p, boxes)), boxes, atol=1e-3)
    # The whole frame maps onto the unpadded part of the canvas, centred.
    x1, y1, x2, y2 = to_input(p, boxes[:1])[0]
    assert min(x1, y1) >= 0 and max(x2, y2) <= 640 + 1e-3
    assert abs((x1 + x2) / 2 - 320) <= 0.5 and abs((y1 + y2) / 2 - 320) <= 0.5


def test_pixels_land_where_the_placement_says() -> None:
    # A white rectangle on a KITTI-sized frame: its extent in the canvas, mapped back with
    # boxes_to_frame, is the rectangle again to within one canvas pixel (1/scale frame px).
    frame = np.zeros((375, 1242, 3), np.uint8)
    frame[100:250, 300:500] = 255
    canvas = np.empty((640, 640, 3), np.uint8)
    p = place(frame, canvas)
    ys, xs = np.nonzero(canvas[..., 0] > 127)
    found = np.array([[xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]], np.float32)
    np.testing.assert_allclose(to_frame(p, found), [[300, 100, 500, 250]], atol=1 / p.scale[0])
    assert canvas[0, 0, 0] == PAD_VALUE  # padding above the frame


def test_stretch_and_no_enlarging() -> None:
    canvas = np.empty((416, 416, 3), np.uint8)
    stretched = place(np.zeros((375, 1242, 3), np.uint8), canvas, keep_ratio=False)
    assert stretched.scale == pytest.approx((416 / 1242, 416 / 375))
    small = place(np.zeros((100, 200, 3), np.uint8), canvas, center=False, max_scale=1.0,
                  origin_px=(50.0, 60.0))
    assert small.scale == (1.0, 1.0) and small.pad_px == (0.0, 0.0)
    np.testing.assert_allclose(to_frame(small, np.array([[0, 0, 10, 10]], np.float32)),
                               [[50, 60, 60, 70]])


def test_the_fast_shrink_matches_one_area_resize() -> None:
    # The service shrinks 1280x720 to 416x234 by an exact halving first: the same Placement
    # as one INTER_AREA resize, and pixels within a few grey levels of it on a textured frame.
    rng = np.random.default_rng(7)
    frame = cv2.GaussianBlur(rng.integers(0, 256, (720, 1280, 3), dtype=np.uint8), (0, 0), 2.0)
    frame[300:500, 600:640] = 255  # a hard-edged bright object
    fast, area = np.empty((256, 416, 3), np.uint8), np.empty((256, 416, 3), np.uint8)
    p_fast = place(frame, fast, center=False)
    p_area = place(frame, area, center=False, shrink="area")
    assert p_fast == p_area and p_fast.scale == (416 / 1280, 234 / 720)
    diff = np.abs(fast.astype(np.int16) - area.astype(np.int16))
    assert diff.mean() < 1.0 and diff.max() <= 8
    assert not np.array_equal(fast, area)  # two resamplers, not one under two names
    # The object's extent is the same in both.
    for canvas in (fast, area):
        ys, xs = np.nonzero(canvas[..., 0] > 200)
        assert abs(xs.min() - 600 * 416 / 1280) <= 1 and abs(xs.max() + 1 - 640 * 416 / 1280) <= 1
        assert abs(ys.min() - 300 * 234 / 720) <= 1 and abs(ys.max() + 1 - 500 * 234 / 720) <= 1

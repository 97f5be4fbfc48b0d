"""ROI polygon tests against OpenCV's pointPolygonTest."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from app.geometry.polygon import PolygonEdges, polygon_self_intersects


def points_in_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    return PolygonEdges.from_vertices(polygon).contains(points.reshape(-1, 2))

PAPER_ROI = np.array([(0, 720), (0, 421), (82, 402), (329, 358), (428, 340), (480, 332),
                      (559, 332), (819, 336), (869, 347), (964, 366), (1197, 414), (1280, 433),
                      (1280, 720)], dtype=np.float64)
CONCAVE = np.array([(0, 0), (10, 0), (10, 10), (5, 3), (0, 10)], dtype=np.float64)


@pytest.mark.parametrize("polygon", [PAPER_ROI, CONCAVE * 50], ids=["paper", "concave"])
def test_matches_opencv_on_random_points(polygon: np.ndarray) -> None:
    pts = np.random.default_rng(0).uniform(-20, 1300, (3000, 2))
    inside = points_in_polygon(pts, polygon)
    contour = polygon.astype(np.float32).reshape(-1, 1, 2)
    dist = np.array([cv2.pointPolygonTest(contour, (float(x), float(y)), True) for x, y in pts])
    clear = np.abs(dist) > 1e-6  # points on an edge may go either way
    np.testing.assert_array_equal(inside[clear], dist[clear] > 0)
    assert 0 < inside.sum() < len(pts)


def test_empty_and_nan_points() -> None:
    assert points_in_polygon(np.zeros((0, 2)), CONCAVE).shape == (0,)
    assert not points_in_polygon(np.array([[np.nan, 5.0]]), CONCAVE)[0]


@pytest.mark.parametrize(
    ("polygon", "crosses"),
    [
        (CONCAVE, False),
        (PAPER_ROI, False),
        (np.array([(0, 0), (1, 0), (0, 1)], dtype=float), False),
        (np.array([(0, 0), (10, 10), (10, 0), (0, 10)], dtype=float), True),  # bow tie
        # an edge doubling back along the previous one
        (np.array([(0, 0), (10, 0), (10, 10), (10, 5), (0, 10)], dtype=float), True),
        (np.array([(0, 0), (10, 0), (5, 0), (5, 5)], dtype=float), True),  # collinear overlap
    ],
)
def test_self_intersection(polygon: np.ndarray, crosses: bool) -> None:
    assert polygon_self_intersects(polygon) is crosses

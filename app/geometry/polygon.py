"""Polygon tests for the ROI, vectorised over points and edges."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.core.types import F64


@dataclass(frozen=True, eq=False)
class PolygonEdges:
    """A closed polygon's edges, prepared once for many `contains` calls.

    ax, ay: (M,) edge start points; by: (M,) end y; slope: (M,) dx/dy (0 for horizontal
    edges, which never straddle a horizontal line anyway).
    """

    ax: F64
    ay: F64
    by: F64
    slope: F64

    @classmethod
    def from_vertices(cls, polygon: F64) -> PolygonEdges:
        """From (M, 2) vertices in order (closed implicitly)."""
        a = np.asarray(polygon, dtype=np.float64).reshape(-1, 2)
        b = np.roll(a, -1, axis=0)
        dy = b[:, 1] - a[:, 1]
        slope = np.divide(b[:, 0] - a[:, 0], dy, out=np.zeros(len(a)), where=dy != 0)
        return cls(ax=a[:, 0].copy(), ay=a[:, 1].copy(), by=b[:, 1].copy(), slope=slope)

    def contains(self, points: F64) -> npt.NDArray[np.bool_]:
        """Even-odd rule for (N, 2) points -> (N,) bool; one (N, M) array, no loop.

        Points exactly on an edge may fall either side. NaN points are outside.
        """
        px, py = points[:, :1], points[:, 1:2]
        # Edges that straddle the horizontal line through each point (half-open, so a
        # vertex on the line is counted once), and whether the crossing lies to the right.
        straddles = (self.ay > py) != (self.by > py)
        right = px < self.ax + (py - self.ay) * self.slope
        inside: npt.NDArray[np.bool_] = ((straddles & right).sum(axis=1) & 1) == 1
        return inside


def polygon_self_intersects(polygon: F64) -> bool:
    """True where two non-adjacent edges of the closed (M, 2) polygon touch or cross."""
    a = np.asarray(polygon, dtype=np.float64).reshape(-1, 2)
    m = len(a)
    b = np.roll(a, -1, axis=0)
    i, j = np.triu_indices(m, k=2)
    # Edge 0 and edge m-1 share the first vertex.
    keep = ~((i == 0) & (j == m - 1))
    i, j = i[keep], j[keep]
    p, r = a[i], b[i] - a[i]
    q, s = a[j], b[j] - a[j]

    def cross(u: F64, v: F64) -> F64:
        out: F64 = u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]
        return out

    # Orientation signs of each segment's end points relative to the other segment.
    d1, d2 = cross(r, q - p), cross(r, q + s - p)
    d3, d4 = cross(s, p - q), cross(s, p + r - q)
    proper = (d1 * d2 < 0) & (d3 * d4 < 0)

    def on_segment(o: F64, d: F64, x: F64, orient: F64) -> npt.NDArray[np.bool_]:
        lo, hi = np.minimum(o, o + d), np.maximum(o, o + d)
        within = np.all((x >= lo) & (x <= hi), axis=1)
        result: npt.NDArray[np.bool_] = (orient == 0) & within
        return result

    touching = (
        on_segment(p, r, q, d1)
        | on_segment(p, r, q + s, d2)
        | on_segment(q, s, p, d3)
        | on_segment(q, s, p + r, d4)
    )
    return bool(np.any(proper | touching))

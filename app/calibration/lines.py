"""Edges of a camera's frame that are straight in the scene: chains of pixels for the lens fit.

Painted lines, kerbs, door frames and building edges are straight in the world, so through
a lens with radial distortion they bow away from the image centre (barrel) or towards it
(pincushion). `find_straight_edges` returns long edge chains that are nearly straight:
Canny edges, traced as contours, split at their corners by a polygon approximation whose
tolerance leaves room for the bow of a strongly distorted lens; a chain is kept when it is
long (``MIN_LENGTH_SHARE`` of the diagonal) and lies within that tolerance of one line.
The walk fit then keeps only the chains that are straight under its fitted k1, so curved
things (a roundabout, a car's roof) do not pull the lens.
"""

from __future__ import annotations

import itertools
import math

import cv2
import numpy as np

from app.core.types import F64, U8

MIN_LENGTH_SHARE = 0.10
# The bow allowed before the fit: a share of the diagonal (k1 at the corner of a strongly
# barrel-distorted CCTV lens bends a long line by about 1 % of the diagonal).
BOW_SHARE = 0.012
MAX_EDGES = 40
POINTS_PER_EDGE = 40


def find_straight_edges(frame: U8, *, max_edges: int = MAX_EDGES) -> list[F64]:
    """(M_i, 2) pixel chains of long, nearly straight edges of a BGR or grey frame.

    At most ``max_edges`` chains, longest first, each subsampled to ``POINTS_PER_EDGE``
    points spread along it. Empty when the frame has no long edges.
    """
    grey = frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    h, w = grey.shape[:2]
    diagonal = math.hypot(w, h)
    blurred = cv2.GaussianBlur(grey, (5, 5), 1.2)
    median = float(np.median(blurred))
    edges = cv2.Canny(blurred, max(10.0, 0.66 * median), min(255.0, max(40.0, 1.33 * median)))
    contours, _ = cv2.findContours(edges, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    min_length = MIN_LENGTH_SHARE * diagonal
    tolerance = max(3.0, BOW_SHARE * diagonal)
    found: list[tuple[float, F64]] = []
    for contour in contours:
        if len(contour) < 0.5 * min_length:
            continue
        pts = contour.reshape(-1, 2).astype(np.float64)
        corners = cv2.approxPolyDP(contour, tolerance, False).reshape(-1, 2)
        index = [int(np.argmin(np.sum((pts - c) ** 2, axis=1))) for c in corners]
        for a, b in itertools.pairwise(index):
            lo, hi = min(a, b), max(a, b)
            chain = pts[lo:hi + 1]
            length = float(np.linalg.norm(chain[-1] - chain[0]))
            if length < min_length or len(chain) < 10:
                continue
            centred = chain - chain.mean(axis=0)
            normal = np.linalg.svd(centred, full_matrices=False)[2][-1]
            if np.max(np.abs(centred @ normal)) > tolerance:
                continue
            take = np.linspace(0, len(chain) - 1, min(POINTS_PER_EDGE, len(chain))).astype(int)
            found.append((length, chain[take]))
    found.sort(key=lambda item: -item[0])
    return _distinct([chain for _, chain in found])[:max_edges]


def _distinct(chains: list[F64]) -> list[F64]:
    """Drop chains that retrace a longer one (a contour runs along both sides of an edge)."""
    kept: list[F64] = []
    for chain in chains:
        mid = chain[len(chain) // 2]
        if any(np.min(np.linalg.norm(other - mid, axis=1)) < 4.0 for other in kept):
            continue
        kept.append(chain)
    return kept

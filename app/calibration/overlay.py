"""The visual check of a calibration: what the camera model says, drawn on a real frame.

Drawn on the frame as the camera sees it (distorted pixels):

* a 1 m grid on the ground, from the nearest ground the frame shows to the ROI's far edge
  (or to where the ground becomes too thin to read), with every 5 m labelled;
* the horizon (the ground's vanishing line), where it falls inside the frame;
* the ROI;
* ground markers, when the profile has them: the clicked pixel (circle), where the fitted
  ground puts the surveyed point (cross) and a line between the two;
* the region a walk calibration covered (its feet's image box and depth range, outlined
  in cyan and labelled with the depths): people measured outside it are extrapolated and
  get a larger σ;
* the observations used by a fit: the foot–head segment, green for inliers, red for
  outliers, with the height the fitted camera measures for it; of many, a sample spread
  over the image (one per patch of it, outliers first) is drawn, every foot as a dot, and
  the caption says how many of how many are drawn.

A right calibration puts the grid's squares square on the floor's own lines, its rows
level with the kerbs, the horizon on the vanishing point of the scene's long lines, and
every reference walker's label near their true height.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from app.core.types import F64, U8
from app.geometry.camera import CameraGeometry, distort_points

GRID = (60, 200, 60)
GRID_MAJOR = (40, 255, 40)
HORIZON = (0, 220, 255)
ROI = (255, 160, 40)
MARKER = (255, 255, 255)
REPROJECTED = (255, 0, 255)
INLIER = (60, 255, 60)
OUTLIER = (40, 40, 255)
COVERED = (255, 255, 0)
# The covered region is found on a grid of this many pixels a step, then outlined.
_COVERAGE_STEP_PX = 4
# The grid stops where one metre of depth spans fewer rows than this (too thin to read).
_MIN_ROWS_PER_M = 3.0
_MAX_FAR_M = 150.0
_SAMPLES = 120
#: At most this many foot–head segments are drawn, of which at most _MAX_LABELS labelled;
#: the sample takes one observation per square patch of 1/_SAMPLE_CELLS of the image side.
_MAX_SEGMENTS = 120
_MAX_LABELS = 40
_SAMPLE_CELLS = 16


@dataclass(frozen=True, eq=False)
class Observations:
    """What a fit used: head_px, foot_px (N, 2) raw pixels; height_m (N,) as measured with
    the fitted camera (NaN: none); inlier (N,) bool."""

    head_px: F64
    foot_px: F64
    height_m: F64
    inlier: npt.NDArray[np.bool_]


def ground_to_pixels(geometry: CameraGeometry, ground_xz_m: F64) -> F64:
    """(N, 2) ground points (the geometry's ground frame, metres) -> (N, 2) raw pixels;
    NaN for points behind the camera."""
    g = np.asarray(ground_xz_m, dtype=np.float64).reshape(-1, 2) - geometry.camera_position
    q = np.column_stack([g, np.ones(len(g))])
    rays = q @ np.linalg.inv(geometry.ray_to_ground).T
    ahead = rays[:, 2] > 1e-9
    rays = np.where(ahead[:, None], rays, np.nan)
    px = rays @ geometry.K.T
    undistorted = px[:, :2] / px[:, 2:3]
    out = np.full_like(undistorted, np.nan)
    ok = np.isfinite(undistorted).all(axis=1)
    out[ok] = distort_points(undistorted[ok], geometry.K, geometry.distortion_model,
                             geometry.distortion)
    return out


def pixels_to_ground(geometry: CameraGeometry, undistorted_px: F64) -> F64:
    """(N, 2) undistorted pixels -> (N, 2) ground points in metres (NaN beyond the horizon)."""
    p = np.asarray(undistorted_px, dtype=np.float64).reshape(-1, 2)
    rays = p @ geometry.K_inv[:, :2].T + geometry.K_inv[:, 2]
    mapped = rays @ geometry.ray_to_ground.T
    w = mapped[:, 2]
    ground = mapped[:, :2] / np.where(w > 0, w, np.nan)[:, None]
    return np.asarray(ground + geometry.camera_position, dtype=np.float64)


def grid_extent_m(geometry: CameraGeometry) -> tuple[float, float, float]:
    """(near z, far z, half width x) of the ground the grid covers, metres."""
    w, h = geometry.image_size
    cols = np.linspace(0, w - 1, 9)
    rows = np.linspace(0, h - 1, 200)
    grid = np.array([[u, v] for v in rows for u in cols])
    ground = pixels_to_ground(geometry, geometry.undistort(grid))
    z = ground[:, 1].reshape(len(rows), len(cols))
    finite = np.isfinite(z) & (z > 0)
    if not finite.any():
        raise ValueError("no ground is in view of this camera; the grid cannot be drawn")
    near = float(np.nanmin(np.where(finite, z, np.nan)))
    if geometry.roi is not None:
        roi_ground = pixels_to_ground(geometry, geometry.roi)[:, 1]
        roi_ground = roi_ground[np.isfinite(roi_ground) & (roi_ground > 0)]
        far = float(roi_ground.max()) if roi_ground.size else near + 10.0
    else:
        # Where a metre of depth still spans a few rows down the central column.
        centre = z[:, len(cols) // 2]
        dz = np.abs(np.diff(centre)) / (rows[1] - rows[0])
        readable = np.isfinite(centre[1:]) & (dz > 0) & (1.0 / np.where(dz > 0, dz, 1) >=
                                                           _MIN_ROWS_PER_M)
        far = float(np.nanmax(np.where(readable, centre[1:], np.nan))) if readable.any() \
            else near + 10.0
    far = min(max(far, near + 1.0), _MAX_FAR_M)
    x = ground[:, 0][finite.ravel() & (ground[:, 1] <= far)]
    half = float(np.nanmax(np.abs(x))) if x.size else far
    return near, far, min(max(half, 2.0), _MAX_FAR_M)


def _polyline(image: U8, points: F64, color: tuple[int, int, int], thickness: int) -> None:
    """Draw the finite runs of a (K, 2) pixel polyline."""
    h, w = image.shape[:2]
    ok = np.isfinite(points).all(axis=1) & (np.abs(points) < 4 * max(w, h)).all(axis=1)
    run: list[F64] = []
    for p, good in zip(points, ok, strict=True):
        if good:
            run.append(p)
        elif run:
            _draw_run(image, run, color, thickness)
            run = []
    if run:
        _draw_run(image, run, color, thickness)


def _draw_run(image: U8, run: list[F64], color: tuple[int, int, int], thickness: int) -> None:
    if len(run) < 2:
        return
    pts = np.round(np.array(run) * 16).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(image, [pts], False, color, thickness, cv2.LINE_AA, shift=4)


def _label(image: U8, text: str, at: tuple[float, float], color: tuple[int, int, int],
           scale: float) -> None:
    """Text on a dark box (a thicker outline would not line up: Hershey glyphs widen)."""
    x, y = round(at[0]), round(at[1])
    thickness = max(1, round(scale * 2))
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    cv2.rectangle(image, (x - 2, y - th - 3), (x + tw + 2, y + base), (0, 0, 0), -1)
    cv2.putText(image, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, color, thickness,
                cv2.LINE_AA)


def draw_calibration_overlay(
    image_bgr: U8,
    geometry: CameraGeometry,
    *,
    markers: tuple[F64, F64] | None = None,
    observations: Observations | None = None,
    title: str = "",
) -> U8:
    """A copy of the (H, W, 3) frame with the calibration drawn on it (module docstring).

    geometry: the camera at this frame's size. markers: (pixels (M, 2) raw, ground (M, 2)
    metres) in the geometry's ground frame. title: one line written at the top left.
    """
    h, w = image_bgr.shape[:2]
    if (w, h) != tuple(geometry.image_size):
        geometry = geometry.scaled_to(w, h)
    out = image_bgr.copy()
    scale = max(0.8, min(w, h) / 700.0)
    grid_layer = out.copy()
    near, far, half = grid_extent_m(geometry)
    z_lines = np.arange(math.ceil(near), math.floor(far) + 1)
    x_lines = np.arange(-math.floor(half), math.floor(half) + 1)
    zs = np.linspace(near, far, _SAMPLES)
    xs = np.linspace(-half, half, _SAMPLES)
    for x in x_lines:
        px = ground_to_pixels(geometry, np.column_stack([np.full(_SAMPLES, x), zs]))
        major = x == 0
        _polyline(grid_layer, px, GRID_MAJOR if major else GRID, 2 if major else 1)
    for z in z_lines:
        px = ground_to_pixels(geometry, np.column_stack([xs, np.full(_SAMPLES, z)]))
        major = z % 5 == 0
        _polyline(grid_layer, px, GRID_MAJOR if major else GRID, 2 if major else 1)
    cv2.addWeighted(grid_layer, 0.75, out, 0.25, 0.0, dst=out)
    for z in z_lines[z_lines % 5 == 0]:
        at = ground_to_pixels(geometry, np.array([[0.0, float(z)]]))[0]
        if np.isfinite(at).all() and 0 <= at[0] < w and 0 <= at[1] < h:
            _label(out, f"{int(z)} m", (at[0] + 4, at[1] - 4), GRID_MAJOR, 0.6 * scale)

    _draw_horizon(out, geometry, scale)
    if geometry.roi is not None:
        ring = np.vstack([geometry.roi, geometry.roi[:1]])
        dense = np.vstack([np.linspace(a, b, 40) for a, b in itertools.pairwise(ring)])
        _polyline(out, distort_points(dense, geometry.K, geometry.distortion_model,
                                      geometry.distortion), ROI, 2)
    if geometry.calibration is not None and geometry.calibration.coverage is not None:
        _draw_coverage(out, geometry, scale)
    if markers is not None:
        _draw_markers(out, geometry, markers, scale)
    if observations is not None:
        _draw_observations(out, observations, scale)
    if title:
        _label(out, title, (10, 30 * scale), (255, 255, 255), 0.7 * scale)
    return out


def covered_mask(geometry: CameraGeometry, step: int = _COVERAGE_STEP_PX) -> npt.NDArray[np.bool_]:
    """(H, W) bool: the frame's pixels (distorted, as seen) where a foot stands inside the
    region the calibration covered (its feet's undistorted box and depth range), found on
    a grid of ``step`` px; all False without a pose or a recorded coverage."""
    w, h = geometry.image_size
    mask = np.zeros((h, w), dtype=bool)
    cal, pose = geometry.calibration, geometry.pose
    if cal is None or cal.coverage is None or pose is None:
        return mask
    c = cal.coverage
    us, vs = np.arange(0, w, step, dtype=np.float64), np.arange(0, h, step, dtype=np.float64)
    grid = np.stack(np.meshgrid(us, vs), axis=-1).reshape(-1, 2)
    foot = geometry.undistort(grid)
    rays = foot @ geometry.K_inv[:, :2].T + geometry.K_inv[:, 2]
    down = rays @ pose.up
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(down < 0, pose.height_m / -down, np.nan)
    inside = ((foot[:, 0] >= c.u_px[0]) & (foot[:, 0] <= c.u_px[1])
              & (foot[:, 1] >= c.v_px[0]) & (foot[:, 1] <= c.v_px[1])
              & (depth >= c.depth_m[0]) & (depth <= c.depth_m[1]))
    small = inside.reshape(len(vs), len(us)).astype(np.uint8)
    big = cv2.resize(small, (len(us) * step, len(vs) * step), interpolation=cv2.INTER_NEAREST)
    mask[:, :] = big[:h, :w] > 0
    return mask


def _draw_coverage(image: U8, geometry: CameraGeometry, scale: float) -> None:
    """Outline the covered region (the frame inside it untouched) and label its depths."""
    mask = covered_mask(geometry)
    if not mask.any():
        return
    cal = geometry.calibration
    assert cal is not None and cal.coverage is not None
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(image, contours, -1, COVERED, max(2, round(2 * scale)), cv2.LINE_AA)
    near, far = cal.coverage.depth_m
    rows, cols = np.nonzero(mask)
    top = int(np.argmin(rows))
    _label(image, f"calibrated {near:.1f}-{far:.1f} m", (float(cols[top]) + 6,
                                                          float(rows[top]) + 22 * scale),
           COVERED, 0.6 * scale)


def _draw_horizon(image: U8, geometry: CameraGeometry, scale: float) -> None:
    w, h = geometry.image_size
    # Ground points at infinity: rays r with (ray_to_ground r)_w = 0, i.e. m · K⁻¹ p = 0.
    line = geometry.K_inv.T @ geometry.ray_to_ground[2]
    a, b, c = line
    if abs(b) < 1e-12:
        return
    us = np.linspace(-0.5 * w, 1.5 * w, 400)
    vs = -(a * us + c) / b
    undistorted = np.column_stack([us, vs])
    pts = distort_points(undistorted, geometry.K, geometry.distortion_model, geometry.distortion)
    inside = (pts[:, 0] >= 0) & (pts[:, 0] < w) & (pts[:, 1] >= 0) & (pts[:, 1] < h)
    if not inside.any():
        return
    for start in range(0, len(pts) - 1, 8):  # dashed
        _polyline(image, pts[start:start + 5], HORIZON, 2)
    first = pts[np.flatnonzero(inside)[0]]
    _label(image, "horizon", (first[0] + 6, first[1] - 8), HORIZON, 0.6 * scale)


def _draw_markers(image: U8, geometry: CameraGeometry, markers: tuple[F64, F64],
                  scale: float) -> None:
    pixels, ground = markers
    projected = ground_to_pixels(geometry, ground)
    r = max(4, round(6 * scale))
    for clicked, fitted in zip(pixels, projected, strict=True):
        c = (round(clicked[0]), round(clicked[1]))
        cv2.circle(image, c, r, MARKER, 2, cv2.LINE_AA)
        if np.isfinite(fitted).all():
            f = (round(fitted[0]), round(fitted[1]))
            cv2.line(image, c, f, REPROJECTED, 1, cv2.LINE_AA)
            cv2.drawMarker(image, f, REPROJECTED, cv2.MARKER_CROSS, 2 * r, 2, cv2.LINE_AA)


def sample_observations(obs: Observations, image_size: tuple[int, int],
                        limit: int = _MAX_SEGMENTS) -> npt.NDArray[np.int64]:
    """Indices of at most ``limit`` observations spread over the image: one per square
    patch (1/_SAMPLE_CELLS of the longer side) of the foot, outliers' patches first, then
    evenly thinned; all of them when there are no more than ``limit``."""
    n = len(obs.foot_px)
    if n <= limit:
        return np.arange(n, dtype=np.int64)
    cell = max(image_size) / _SAMPLE_CELLS
    foot = np.nan_to_num(obs.foot_px, nan=-1.0)
    patch = np.floor(foot / cell).astype(np.int64)
    key = patch[:, 0] * (_SAMPLE_CELLS * 4 + 1) + patch[:, 1]
    chosen: list[npt.NDArray[np.int64]] = []
    for group in (np.flatnonzero(~obs.inlier), np.flatnonzero(obs.inlier)):
        _, first = np.unique(key[group], return_index=True)
        chosen.append(np.sort(group[first]))
    outliers, inliers = chosen
    outliers = outliers[np.linspace(0, len(outliers) - 1, min(len(outliers), limit // 4))
                        .round().astype(np.int64)] if len(outliers) else outliers
    room = limit - len(outliers)
    if len(inliers) > room:
        inliers = inliers[np.linspace(0, len(inliers) - 1, room).round().astype(np.int64)]
    return np.sort(np.concatenate([outliers, inliers])).astype(np.int64)


def _draw_observations(image: U8, obs: Observations, scale: float) -> None:
    n = len(obs.head_px)
    h, w = image.shape[:2]
    drawn = sample_observations(obs, (w, h))
    if len(drawn) < n:
        # Every foot as a dot: where the walkers went, under the sample's segments.
        dots = image.copy()
        for i in range(n):
            foot = obs.foot_px[i]
            if np.isfinite(foot).all():
                cv2.circle(dots, (round(foot[0]), round(foot[1])), 1,
                           INLIER if obs.inlier[i] else OUTLIER, -1)
        cv2.addWeighted(dots, 0.6, image, 0.4, 0.0, dst=image)
        _label(image, f"{len(drawn)} of {n} observations drawn", (10, h - 12 * scale),
               (255, 255, 255), 0.5 * scale)
    picks = drawn[np.linspace(0, len(drawn) - 1, min(len(drawn), _MAX_LABELS)).round()
                  .astype(np.int64)] if len(drawn) else drawn
    labelled = set(picks.tolist())
    for i in drawn.tolist():
        color = INLIER if obs.inlier[i] else OUTLIER
        head = (round(obs.head_px[i, 0]), round(obs.head_px[i, 1]))
        foot = (round(obs.foot_px[i, 0]), round(obs.foot_px[i, 1]))
        cv2.line(image, foot, head, color, 2, cv2.LINE_AA)
        cv2.circle(image, foot, 3, color, -1, cv2.LINE_AA)
        if i in labelled and math.isfinite(obs.height_m[i]):
            _label(image, f"{obs.height_m[i]:.2f}", (head[0] + 4, head[1] - 4), color,
                   0.45 * scale)

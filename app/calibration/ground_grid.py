"""What a calibration looks like on its image: a ground grid, the horizon and the ROI.

Pure geometry on a compiled CameraGeometry: ground points (x right, z forward, metres, in
the frame the service reports ``ground_xz_m`` in) are mapped to original (distorted) image
pixels through the inverse of the camera's image -> ground homography and its lens model.
The web UI draws these polylines over the frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.core.types import F64, Mask
from app.geometry.camera import CameraGeometry, apply_homography, distort_points

#: Undistorted pixels further than this share of the frame outside it are not drawn: a
#: strong lens model (the paper camera's k3 = 7.6) folds back on itself out there.
_MARGIN = 0.15
_SAMPLES = 48
_MAX_LINES = 60
_MAX_RANGE_M = 120.0


@dataclass(frozen=True)
class GridLine:
    """One ground line: ``axis`` "x" (a line of constant x) or "z", at ``value_m``;
    ``segments``: polylines in original image pixels, each (K, 2), split where the line
    leaves the drawable part of the frame."""

    axis: str
    value_m: float
    segments: list[F64]


def _drawable(geometry: CameraGeometry, undistorted: F64) -> Mask:
    w, h = geometry.image_size
    u, v = undistorted[:, 0], undistorted[:, 1]
    inside = (u >= -_MARGIN * w) & (u <= (1 + _MARGIN) * w)
    return np.asarray(inside & (v >= -_MARGIN * h) & (v <= (1 + _MARGIN) * h), dtype=bool)


def image_to_ground(geometry: CameraGeometry, pixels_px: F64) -> tuple[F64, Mask]:
    """(N, 2) original pixels -> (N, 2) ground (x, z) m and (N,) True where on the ground ahead."""
    undist = geometry.undistort(np.asarray(pixels_px, dtype=np.float64).reshape(-1, 2))
    rays = undist @ geometry.K_inv[:, :2].T + geometry.K_inv[:, 2]
    mapped = rays @ geometry.ray_to_ground.T
    ahead = np.asarray(mapped[:, 2] > 1e-12, dtype=bool)
    w = np.where(ahead, mapped[:, 2], 1.0)
    return mapped[:, :2] / w[:, None] + geometry.camera_position, ahead


def ground_to_image(geometry: CameraGeometry, ground_xz_m: F64) -> tuple[F64, Mask]:
    """(N, 2) ground (x, z) m -> (N, 2) original pixels and (N,) True where drawable.

    Not drawable: behind the camera or beyond the horizon, or far outside the frame.
    """
    g: F64 = np.asarray(ground_xz_m, dtype=np.float64).reshape(-1, 2) - geometry.camera_position
    H_inv: F64 = np.asarray(np.linalg.inv(geometry.homography), dtype=np.float64)
    p = apply_homography(H_inv, g)
    with np.errstate(divide="ignore", invalid="ignore"):
        undist = p[:, :2] / p[:, 2:]
    finite = np.asarray(np.isfinite(undist).all(axis=1), dtype=bool)
    undist = np.where(finite[:, None], undist, 0.0)
    # The inverse map has no sign: keep the pixels whose forward map lands ahead (w > 0).
    rays = undist @ geometry.K_inv[:, :2].T + geometry.K_inv[:, 2]
    ahead = np.asarray((rays @ geometry.ray_to_ground.T)[:, 2] > 0.0, dtype=bool)
    ok = finite & ahead & _drawable(geometry, undist)
    pixels = np.full_like(undist, np.nan)
    if ok.any():
        pixels[ok] = distort_points(
            undist[ok], geometry.K, geometry.distortion_model, geometry.distortion
        )
    return pixels, ok


def horizon(geometry: CameraGeometry) -> F64:
    """(K, 2) original pixels along the horizon (where w of the homography is 0), or (0, 2)
    when it does not cross the drawable frame."""
    w = geometry.image_size[0]
    h3 = geometry.ray_to_ground[2] @ geometry.K_inv  # w as a function of undistorted (u, v, 1)
    if abs(h3[1]) < 1e-15:
        return np.zeros((0, 2))
    u = np.linspace(-_MARGIN * w, (1 + _MARGIN) * w, _SAMPLES)
    v = -(h3[0] * u + h3[2]) / h3[1]
    undist = np.column_stack([u, v])
    keep = _drawable(geometry, undist)
    if keep.sum() < 2:
        return np.zeros((0, 2))
    return distort_points(undist[keep], geometry.K, geometry.distortion_model, geometry.distortion)


def _footprint(geometry: CameraGeometry) -> F64:
    """(M, 2) ground points spanning what the camera measures: the ROI, else the frame."""
    w, h = geometry.image_size
    if geometry.roi is not None:
        outline = distort_points(geometry.roi, geometry.K, geometry.distortion_model,
                                 geometry.distortion)
    else:
        t = np.linspace(0.0, 1.0, 9)
        outline = np.concatenate([
            np.column_stack([t * (w - 1), np.full_like(t, h - 1.0)]),
            np.column_stack([np.zeros_like(t), t * (h - 1)]),
            np.column_stack([np.full_like(t, w - 1.0), t * (h - 1)]),
        ])
    ground, ahead = image_to_ground(geometry, outline)
    return ground[ahead]


def grid_step_m(span_m: float) -> float:
    """1 m unless that gives more than 60 lines across ``span_m``; then 2, 5, 10 or 20 m."""
    for step in (1.0, 2.0, 5.0, 10.0, 20.0):
        if span_m / step <= _MAX_LINES:
            return step
    return 50.0


def ground_grid(
    geometry: CameraGeometry, step_m: float | None = None
) -> tuple[float, list[GridLine]]:
    """The grid over the camera's measured ground, up to the ROI's far edge.

    Returns (step in metres, lines). The extent is the ground under the ROI (or the frame),
    clipped to 120 m ahead of and to each side of the camera.
    """
    ground = _footprint(geometry)
    if len(ground) == 0:
        return step_m or 1.0, []
    cx, cz = geometry.camera_position
    x_lo = max(float(ground[:, 0].min()), cx - _MAX_RANGE_M)
    x_hi = min(float(ground[:, 0].max()), cx + _MAX_RANGE_M)
    z_lo = max(float(ground[:, 1].min()), cz)
    z_hi = min(float(ground[:, 1].max()), cz + _MAX_RANGE_M)
    step = step_m or grid_step_m(max(x_hi - x_lo, z_hi - z_lo))
    lines: list[GridLine] = []
    t = np.linspace(0.0, 1.0, _SAMPLES)
    xs = np.arange(np.ceil(x_lo / step), np.floor(x_hi / step) + 1) * step
    zs = np.arange(np.ceil(z_lo / step), np.floor(z_hi / step) + 1) * step
    for axis, values, lo, hi in (("x", xs, z_lo, z_hi), ("z", zs, x_lo, x_hi)):
        for value in values.tolist():
            run = lo + t * (hi - lo)
            points = (np.column_stack([np.full_like(run, value), run]) if axis == "x"
                      else np.column_stack([run, np.full_like(run, value)]))
            pixels, ok = ground_to_image(geometry, points)
            segments = _runs(pixels, ok)
            if segments:
                lines.append(GridLine(axis, float(value), segments))
    return step, lines


def _runs(pixels: F64, ok: Mask) -> list[F64]:
    """The stretches of consecutive drawable samples, two points or more each."""
    out: list[F64] = []
    start: int | None = None
    for i, good in enumerate([*ok.tolist(), False]):
        if good and start is None:
            start = i
        elif not good and start is not None:
            if i - start >= 2:
                out.append(pixels[start:i])
            start = None
    return out

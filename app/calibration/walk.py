"""A camera from people walking through the scene: head and foot pixels -> mount, focal, k1.

Model (camera coordinates x right, y down, z forward; the mount as `GroundPose.from_mount`):
the foot pixel, undistorted, gives the ray r_f = K⁻¹(u_f, v_f, 1)ᵀ, which meets the ground
``up · X = −h`` at X_f = h · r_f / (−up · r_f); the head stands ``H`` metres above it,
X_h = X_f + H · up, and is seen at K · X_h, distorted again. The residual of a row is that
predicted head minus the observed head, split along the person (a height error) and across.

Intrinsics: a given K (any fx, fy, skew and principal point) with its distortion is used as
given, the points undistorted through it. Otherwise the principal point is the image
centre and the focal length is fitted under a weak log-normal prior on the horizontal
field of view (``HFOV_PRIOR_DEG`` as ±2σ): a nearly level camera, whose head–foot lines are
parallel for every focal length, still gets heights (they barely depend on f there), with
the prior's uncertainty. One radial coefficient k1 (OpenCV's) is fitted with the pose when
no distortion is given: a weak prior, bounded to a lens that stays monotonic to the image
corner, and tied to straight edges of the scene when a frame gives them. Those edges
that point at the walk's vertical vanishing point (building corners, poles, door frames)
are taken as plumb and tie pitch and roll (and f) as well: their direction is the
vertical's, which a short walk through a narrow lens leaves loose.

Heights: rows of known height (a reference walker) fix the scale; every other track has its
own unknown height, loosely tied to the class prior when a height is known (every person
shapes the geometry, the walker sets the scale), or tied to it (person 1.70 ± 0.07 m) when
none is.

Noise: a row's head residual has the marking noise of head and foot (σ_m per coordinate,
both directions) plus, along the person, gait and posture scatter σ_p in metres (about
1.7 cm: a height scatter, so its pixels scale with the person's pixel height). Both are
fitted from the residuals of ``MIN_ROWS_FOR_NOISE`` rows or more. The fit: trust-region
least squares with a Cauchy loss from closed-form starts (the vertical vanishing point for
each focal length tried; the median height ratio for h), then rows beyond
``OUTLIER_SIGMAS`` robust σ marked as outliers (only with ``MIN_ROWS_FOR_OUTLIERS`` rows or
more: a short walk cannot tell its outliers), then a soft-L1 fit of the inliers whose
Jacobian gives the covariance. Two fits to the two halves of the rows give a model-error
floor: their disagreement beyond their own noise.

Refused, with what to do: too few rows, too little spread in rows or depth, marks outside
the image, a non-physical k1 and a fit that ends on its bounds.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt
from scipy.optimize import OptimizeResult, least_squares
from scipy.sparse import lil_matrix

from app.calibration.errors import CalibrationError
from app.core.types import F64, I64, Mask
from app.geometry.calibrated import Coverage, FittedCalibration
from app.geometry.camera import CameraGeometry, DistortionModel, undistort_points
from app.geometry.pose import GroundPose
from app.geometry.uncertainty import (
    calibration_height_sigma,
    fitted_height_sigma,
    mount_geometry,
)

MIN_OBSERVATIONS = 5
# Outliers are only told from the rest with this many rows, the noise fitted with this many.
MIN_ROWS_FOR_OUTLIERS = 15
MIN_ROWS_FOR_NOISE = 15
# A whitened 2-D head residual longer than this many robust standard deviations marks an
# outlier (gross detector mistakes; the soft-L1 loss handles the rest).
OUTLIER_SIGMAS = 5.0
# The halves of the split-half check must part by this many of their σ to show a model error.
SPLIT_SIGNIFICANCE = 2.0
# Cauchy loss scale of the robust start and soft-L1 scale of the final fit, in σ.
LOSS_SCALE = 2.0
SOFT_L1_SCALE = 2.0
# The covariance reads each residual's spread as ψ / (1 − leverage); leverage capped here
# (an observation the fit passes through exactly says nothing of the noise).
MAX_LEVERAGE = 0.9
# Refusals: feet must span this share of the image rows, distances this ratio (p90 / p10),
# and the second principal axis of the feet this share of the first (else roll is unseen).
MIN_ROW_SPAN = 0.10
MIN_DEPTH_RATIO = 1.15
MIN_FOOT_ASPECT = 0.03
# Marks inside this share of the width and height only (feet included): a smaller image's.
CROWDED_SHARE = 0.6
# The weak lens prior: horizontal fields of view of CCTV lenses, degrees, as ±2σ of a
# log-normal; a fitted f whose σ exceeds FOCAL_FROM_PRIOR_REL of it is the prior's.
HFOV_PRIOR_DEG = (40.0, 100.0)
HFOV_PRIOR_LOG_MEAN = 0.5 * (math.log(HFOV_PRIOR_DEG[0]) + math.log(HFOV_PRIOR_DEG[1]))
HFOV_PRIOR_LOG_SIGMA = 0.25 * (math.log(HFOV_PRIOR_DEG[1]) - math.log(HFOV_PRIOR_DEG[0]))
FOCAL_FROM_PRIOR_REL = 0.10
# Radial distortion κ = k1 · (R / f)², the share by which the half-diagonal R moves: a weak
# prior on the lens's k1 (OpenCV's, normalised: CCTV lenses lie within about ±0.4, here
# ±2σ), and bounds short of −4/27, where the lens stops being monotonic at the corner. On
# k1, not κ: a wide lens bends its corner by many times what a narrow one with the same k1
# does, and a prior on κ would pull every wide lens towards none.
K1_PRIOR_SIGMA = 0.2
KAPPA_BOUNDS = (-0.145, 0.25)
# A fit resting on k1's bound is refused only when the observations pull it beyond by more
# than this many of its σ (a lens that would fold); one merely near the limit is physical.
BOUND_PULL_SIGMAS = 3.0
# Posture and gait scatter of a walker's height, m: the start and the fitted range; the
# marking noise's fitted range, px. Free heights' prior widened when a height is known.
POSTURE_SIGMA_M = 0.017
POSTURE_BOUNDS_M = (0.0, 0.08)
_POSTURE_OF_HEIGHT_M = 1.70  # the posture scatter scales with the object: σ_p / 1.70 m
MARKING_BOUNDS_PX = (0.3, 20.0)
FREE_PRIOR_WIDENING = 5.0
# An edge of the frame is kept for the lens when straight to this RMS, px, under the k1 of
# the robust fit (curved things in the scene are not).
LINE_STRAIGHT_PX = 1.5
# An edge of the frame whose direction, undistorted, is within this angle of the direction
# to the robust fit's vertical vanishing point is taken as plumb (a building's corner, a
# pole, a door frame) and constrains pitch, roll (and f) with the walk.
VERTICAL_EDGE_DEG = 1.0
# Search bounds: h m, pitch and roll degrees, focal in image widths.
HEIGHT_BOUNDS_M = (0.2, 200.0)
PITCH_BOUNDS_DEG = (-45.0, 89.0)
ROLL_BOUNDS_DEG = (-45.0, 45.0)
FOCAL_BOUNDS_WIDTHS = (0.15, 15.0)
# Focal lengths tried as starts when none is given: horizontal fields of view, degrees.
_START_HFOV_DEG = (15.0, 30.0, 45.0, 60.0, 75.0, 90.0, 110.0)
_RANSAC_TRIES = 300
# Above this many per-track heights the Jacobian is handed to scipy as sparse (dense is
# faster for few tracks, sparse keeps thousands of video observations tractable).
_SPARSE_TRACKS = 40


@dataclass(frozen=True)
class HeightPrior:
    """Heights of a class of objects: mean and standard deviation, metres."""

    mean_m: float
    sigma_m: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.mean_m) and self.mean_m > 0):
            raise ValueError(f"prior mean height must be > 0 m, got {self.mean_m}")
        if not (math.isfinite(self.sigma_m) and self.sigma_m > 0):
            raise ValueError(f"prior height sigma must be > 0 m, got {self.sigma_m}")


#: Built-in priors: adults (both sexes, shoes on) and passenger cars.
PRIORS: dict[str, HeightPrior] = {
    "person": HeightPrior(1.70, 0.07),
    "car": HeightPrior(1.50, 0.10),
}


@dataclass(frozen=True, eq=False)
class WalkFit:
    """A fitted camera and how well the observations determine it.

    height_m, pitch_deg, roll_deg: the mount (as `GroundPose.from_mount`); focal_px and the
    principal point cx, cy in pixels; focal_fitted: whether f was a parameter.
    parameters: names of the fitted parameters, in the order of ``covariance`` (P, P), in
    m, degrees, degrees and px. observations: N rows; residual_px (N,) length of each
    predicted-minus-observed head; inlier (N,); object_height_m (N,) the height the fit
    gives each row (known, or its track's); measured_height_m (N,) each row measured with
    the fitted camera; distance_m (N,) the foot's depth; rms_px over inliers; sigma_px the
    per-coordinate marking noise and posture_sigma_m the height scatter (m, of a 1.70 m
    person) the residuals show; k1 (± k1_sigma) the fitted radial coefficient (OpenCV's,
    None when not fitted);
    K_matrix the full K; foot_undistorted_px (N, 2) the feet through the lens model;
    focal_from_prior: f is mostly the lens prior's; coverage: the image region (foot_u_px,
    foot_v_px) and depth_m range the inliers cover; noise_scale the whitened residuals'
    variance; model_sigma_rel the split-half model-error floor, a share of a height;
    lines_used: the frame's straight edges that constrained k1; plumb_edges_used: those
    of them taken as plumb (pointing at the vertical vanishing point) that constrained pitch
    and roll.
    """

    height_m: float
    pitch_deg: float
    roll_deg: float
    focal_px: float
    cx: float
    cy: float
    focal_fitted: bool
    parameters: tuple[str, ...]
    covariance: F64
    residual_px: F64
    inlier: Mask
    object_height_m: F64
    measured_height_m: F64
    distance_m: F64
    rms_px: float
    sigma_px: float
    posture_sigma_m: float = POSTURE_SIGMA_M
    k1: float | None = None
    k1_sigma: float | None = None
    K_matrix: F64 | None = None
    foot_undistorted_px: F64 = field(default_factory=lambda: np.zeros((0, 2)))
    focal_from_prior: bool = False
    coverage: dict[str, list[float]] = field(default_factory=dict)
    noise_scale: float = 1.0
    model_sigma_rel: float = 0.0
    lines_used: int = 0
    plumb_edges_used: int = 0

    @property
    def sigma(self) -> dict[str, float]:
        """1-σ of each fitted parameter, in its unit."""
        return {n: float(math.sqrt(max(self.covariance[i, i], 0.0)))
                for i, n in enumerate(self.parameters)}

    @property
    def K(self) -> F64:  # noqa: N802 - the field's name for it
        """(3, 3) the fitted (or given) intrinsic matrix of the undistorted image."""
        if self.K_matrix is not None:
            return self.K_matrix
        return np.array([[self.focal_px, 0.0, self.cx], [0.0, self.focal_px, self.cy],
                         [0.0, 0.0, 1.0]])

    @property
    def pose(self) -> GroundPose:
        """The fitted mount as a ground pose."""
        return GroundPose.from_mount(self.height_m, self.pitch_deg, self.roll_deg)


def predict_head_px(foot_px: F64, object_height_m: F64, K: F64, pose: GroundPose) -> F64:
    """(N, 2) where the head of an object ``object_height_m`` (N,) tall standing on the
    undistorted foot pixel (N, 2) appears. Feet on or above the horizon are clamped just
    below it (their residual is then large, not undefined)."""
    K_inv = np.linalg.inv(K)
    rays = foot_px @ K_inv[:, :2].T + K_inv[:, 2]
    down = np.minimum(rays @ pose.up, -1e-6)
    x_foot = (pose.height_m / -down)[:, None] * rays
    x_head = x_foot + object_height_m[:, None] * pose.up
    projected = x_head @ K.T
    z = np.maximum(projected[:, 2], 1e-6)
    return np.asarray(projected[:, :2] / z[:, None], dtype=np.float64)


def vertical_vanishing_point(head_px: F64, foot_px: F64, scale_px: float) -> F64 | None:
    """(3,) homogeneous point where most head–foot lines meet (RANSAC over pairs), in pixels,
    or None when no pair agrees. Lines are conditioned by ``scale_px`` (the image width)."""
    n = len(head_px)
    centre = 0.5 * (head_px.mean(axis=0) + foot_px.mean(axis=0))
    h = np.column_stack([(head_px - centre) / scale_px, np.ones(n)])
    f = np.column_stack([(foot_px - centre) / scale_px, np.ones(n)])
    lines = np.cross(h, f)
    lines /= np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    direction = (h[:, :2] - f[:, :2]) / np.linalg.norm(h[:, :2] - f[:, :2], axis=1,
                                                       keepdims=True)
    rng = np.random.default_rng(0)
    best: tuple[int, F64] | None = None
    for _ in range(min(_RANSAC_TRIES, n * (n - 1) // 2)):
        i, j = rng.choice(n, size=2, replace=False)
        v = np.cross(lines[i], lines[j])
        if not np.isfinite(v).all() or np.linalg.norm(v) == 0:
            continue
        v /= np.linalg.norm(v)
        count = int(_agrees(v, f, direction).sum())
        if best is None or count > best[0]:
            best = (count, v)
    if best is None:
        return None
    inl = _agrees(best[1], f, direction)
    # The least-squares point of the agreeing lines: their smallest singular vector.
    v = np.linalg.svd(lines[inl])[2][-1] if inl.sum() >= 2 else best[1]
    # Back to pixels: undo the centring and scaling.
    T = np.array([[scale_px, 0.0, centre[0]], [0.0, scale_px, centre[1]], [0.0, 0.0, 1.0]])
    out = T @ v
    return np.asarray(out / np.linalg.norm(out), dtype=np.float64)


def _agrees(v: F64, foot: F64, direction: F64, tol_deg: float = 2.0) -> Mask:
    """Which observations point from their foot towards (or away from) the point v."""
    to_v = v[:2][None, :] - foot[:, :2] * v[2]
    norm = np.linalg.norm(to_v, axis=1)
    cos = np.abs(np.einsum("ij,ij->i", to_v, direction)) / np.where(norm > 0, norm, 1.0)
    return np.asarray(cos >= math.cos(math.radians(tol_deg)), dtype=np.bool_)


def _mount_from_vanishing_point(v: F64, K: F64) -> tuple[float, float] | None:
    """(pitch_deg, roll_deg) of a camera whose vertical vanishing point is v (3,)."""
    down = np.linalg.solve(K, v)
    down /= np.linalg.norm(down)
    up = -down if down[1] > 0 else down
    if up[1] >= 0:
        return None
    pitch = math.degrees(math.asin(float(np.clip(-up[2], -1.0, 1.0))))
    roll = math.degrees(math.atan2(float(up[0]), float(-up[1])))
    return pitch, roll


def radial_undistort(px: F64, centre: tuple[float, float], radius_px: float, kappa: float) -> F64:
    """(N, 2) pixels of the ideal pinhole camera seen through one radial coefficient.

    The lens model is OpenCV's k1 alone, written on pixel radii relative to ``radius_px``
    (the half diagonal): ``p_d − c = (p_u − c)(1 + κ ρ_u²)`` with ρ_u = |p_u − c| / R, so
    k1 = κ f² / R². Solved for ρ_u by Newton's method (monotonic for κ > −4/27)."""
    c = np.asarray(centre, dtype=np.float64)
    d = np.asarray(px, dtype=np.float64) - c
    if kappa == 0.0:
        return np.asarray(px, dtype=np.float64).copy()
    rho_d = np.linalg.norm(d, axis=1) / radius_px
    rho = rho_d.copy()
    for _ in range(12):
        g = rho * (1.0 + kappa * rho * rho) - rho_d
        slope = np.maximum(1.0 + 3.0 * kappa * rho * rho, 0.05)
        rho = np.maximum(rho - g / slope, 0.0)
    scale = np.where(rho_d > 0, rho / np.where(rho_d > 0, rho_d, 1.0), 1.0)
    return np.asarray(c + d * scale[:, None], dtype=np.float64)


def radial_distort(px: F64, centre: tuple[float, float], radius_px: float, kappa: float) -> F64:
    """Inverse of `radial_undistort`: ideal pixels (N, 2) -> pixels through the lens."""
    c = np.asarray(centre, dtype=np.float64)
    d = np.asarray(px, dtype=np.float64) - c
    rho2 = np.einsum("ij,ij->i", d, d) / (radius_px * radius_px)
    return np.asarray(c + d * (1.0 + kappa * rho2)[:, None], dtype=np.float64)


def _square_pixels(K: F64) -> bool:
    return bool(K[0, 0] == K[1, 1] and K[0, 1] == 0.0)


def _isotropic(px: F64, K: F64) -> F64:
    """(N, 2) pixels -> c + fx · K⁻¹ p: the frame in which OpenCV's radial model on the
    normalised coordinates of K is a radial model on pixels (c the principal point)."""
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    y = (px[:, 1] - cy) / fy
    x = (px[:, 0] - cx - s * y) / fx
    return np.asarray(np.column_stack([cx + fx * x, cy + fx * y]), dtype=np.float64)


def _anisotropic(q: F64, K: F64) -> F64:
    """Inverse of `_isotropic`."""
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    x = (q[:, 0] - cx) / fx
    y = (q[:, 1] - cy) / fx
    return np.asarray(np.column_stack([cx + fx * x + s * y, cy + fy * y]), dtype=np.float64)


def _lens_radius_px(K: F64 | None, image_size: tuple[int, int]) -> float:
    """The half diagonal R of the lens model in its isotropic frame: fx times the
    normalised half diagonal, (0.5 w / fx, 0.5 h / fy) (the pixel half diagonal for square
    pixels), so that k1 = κ fx² / R² is OpenCV's k1 of K."""
    w, h = image_size
    if K is None or _square_pixels(K):
        return 0.5 * math.hypot(w, h)
    return float(K[0, 0] * math.hypot(0.5 * w / K[0, 0], 0.5 * h / K[1, 1]))


def kappa_to_k1(kappa: float, focal_px: float, radius_px: float) -> float:
    """OpenCV's k1 of the pixel-radius coefficient κ for a focal length and half diagonal."""
    return float(kappa * focal_px * focal_px / (radius_px * radius_px))


@dataclass(frozen=True)
class _Problem:
    """What the residual function needs; x = [h, pitch rad, roll rad, (f), (κ), (heights)].

    head, foot: (N, 2) pixels (raw, or undistorted by a given lens). row_height (N,): the
    known heights, NaN where the row's track height is a parameter (track_index ≥ 0).
    s_along (N,) and s_across: the standard deviation, px, of the head residual along and
    across the person (marking noise of head and foot plus posture scatter along).
    The lens κ acts radially about (cx, cy) on radii over ``radius_px`` in the isotropic
    frame of ``lens_K`` (a given K with fx ≠ fy or skew; None: the pixels themselves), which
    is OpenCV's k1 = κ fx² / radius_px² on K's normalised coordinates."""

    head: F64
    foot: F64
    row_height: F64
    track_index: I64
    n_tracks: int
    prior_mean_m: F64
    prior_sigma_m: F64
    K_fixed: F64 | None
    cx: float
    cy: float
    fit_kappa: bool
    radius_px: float
    width: int
    s_along: F64
    s_across: float
    weight: F64
    line_points: tuple[F64, ...] = ()
    line_sigma_px: float = 1.0
    lens_K: F64 | None = None  # noqa: N815 - the matrix K
    vertical_points: tuple[F64, ...] = ()

    @property
    def n_camera(self) -> int:
        return 3 + (self.K_fixed is None) + self.fit_kappa

    @property
    def n_edge_rows(self) -> int:
        """Residuals of the frame's edges: each straight edge's points (when κ is fitted)
        and one direction per plumb edge; they follow every other residual."""
        lines = sum(len(p) for p in self.line_points) if self.fit_kappa else 0
        return lines + len(self.vertical_points)

    @property
    def free(self) -> Mask:
        return np.asarray(self.track_index >= 0, dtype=np.bool_)

    def unpack(self, x: F64) -> tuple[float, float, float, F64, float, F64]:
        h, pitch, roll = float(x[0]), float(x[1]), float(x[2])
        i = 3
        if self.K_fixed is None:
            K = self.K(float(x[i]))
            i += 1
        else:
            K = self.K_fixed
        kappa = float(x[i]) if self.fit_kappa else 0.0
        heights = self.row_height.copy()
        free = self.free
        if self.n_tracks:
            heights[free] = x[self.n_camera:][self.track_index[free]]
        return h, pitch, roll, K, kappa, heights

    def K(self, f: float) -> F64:  # noqa: N802
        return np.array([[f, 0.0, self.cx], [0.0, f, self.cy], [0.0, 0.0, 1.0]])

    def undistort(self, px: F64, kappa: float) -> F64:
        """Pixels through the lens (N, 2) -> the pinhole camera's, for coefficient κ."""
        if not kappa:
            return px
        return self._from_lens(radial_undistort(self._to_lens(px), (self.cx, self.cy),
                                                self.radius_px, kappa))

    def distort(self, px: F64, kappa: float) -> F64:
        """Inverse of `undistort`."""
        if not kappa:
            return px
        return self._from_lens(radial_distort(self._to_lens(px), (self.cx, self.cy),
                                              self.radius_px, kappa))

    def _to_lens(self, px: F64) -> F64:
        """Pixels -> the lens's isotropic frame: normalised through ``lens_K`` and scaled
        by its fx about the principal point, where OpenCV's radial model is the pixel one
        (identity for square pixels without skew)."""
        if self.lens_K is None:
            return px
        return _isotropic(px, self.lens_K)

    def _from_lens(self, q: F64) -> F64:
        if self.lens_K is None:
            return q
        return _anisotropic(q, self.lens_K)

    def head_error(self, x: F64) -> tuple[F64, F64]:
        """(along, across) (N,) pixels: predicted minus observed head, along the person
        (foot to head, positive when predicted taller) and across."""
        h, pitch, roll, K, kappa, heights = self.unpack(x)
        pose = GroundPose.from_mount(h, math.degrees(pitch), math.degrees(roll))
        foot_u = self.undistort(self.foot, kappa)
        predicted = predict_head_px(foot_u, heights, K, pose)
        if kappa:
            predicted = self.distort(predicted, kappa)
        d = predicted - self.head
        axis = self.head - self.foot
        axis = axis / np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-9)
        along = -(d[:, 0] * axis[:, 0] + d[:, 1] * axis[:, 1])
        across = d[:, 0] * axis[:, 1] - d[:, 1] * axis[:, 0]
        return along, across

    def residuals(self, x: F64) -> F64:
        along, across = self.head_error(x)
        r = np.column_stack([along / self.s_along, across / self.s_across]) * self.weight[:, None]
        parts = [r.ravel()]
        if self.n_tracks:
            parts.append((x[self.n_camera:] - self.prior_mean_m) / self.prior_sigma_m)
        i = 3
        if self.K_fixed is None:
            f = float(x[i])
            hfov = 2.0 * math.atan(0.5 * self.width / f)
            parts.append(np.array([(math.log(math.degrees(hfov)) - HFOV_PRIOR_LOG_MEAN)
                                   / HFOV_PRIOR_LOG_SIGMA]))
            i += 1
        else:
            f = float(self.K_fixed[0, 0])
        if self.fit_kappa:
            kappa = float(x[i])
            parts.append(np.array([kappa * (f / self.radius_px) ** 2 / K1_PRIOR_SIGMA]))
            if self.line_points:
                parts.append(_line_residuals(self, kappa))
        if self.vertical_points:
            h, pitch, roll, K, kappa, _ = self.unpack(x)
            up = GroundPose.from_mount(h, math.degrees(pitch), math.degrees(roll)).up
            parts.append(_vertical_residuals(self, K @ up, kappa))
        return np.asarray(np.concatenate(parts), dtype=np.float64)

    def sparsity(self) -> lil_matrix:
        """Which parameters each residual depends on (camera: all; heights: their rows)."""
        n = len(self.head)
        n_cam = self.n_camera
        n_extra = (self.K_fixed is None) + self.fit_kappa
        rows = 2 * n + self.n_tracks + n_extra + self.n_edge_rows
        s = lil_matrix((rows, n_cam + self.n_tracks), dtype=int)
        s[: 2 * n, :n_cam] = 1
        for i, t in enumerate(self.track_index.tolist()):
            if t >= 0:
                s[2 * i, n_cam + t] = 1
                s[2 * i + 1, n_cam + t] = 1
        for t in range(self.n_tracks):
            s[2 * n + t, n_cam + t] = 1
        s[2 * n + self.n_tracks:, 3:n_cam] = 1
        if self.vertical_points:
            s[rows - len(self.vertical_points):, 1:n_cam] = 1
        return s


def _line_residuals(problem: _Problem, kappa: float) -> F64:
    """Distances, over ``line_sigma_px``, of each straight edge's points from the best
    line through them once undistorted with κ."""
    out = []
    for pts in problem.line_points:
        u = problem.undistort(pts, kappa)
        centred = u - u.mean(axis=0)
        normal = np.linalg.svd(centred, full_matrices=False)[2][-1]
        # Neighbouring points of one edge share its errors: an edge counts as a few rows.
        out.append(centred @ normal / (problem.line_sigma_px * math.sqrt(len(pts) / 8.0)))
    return np.concatenate(out) if out else np.zeros(0)


def _edge_direction(u: F64) -> tuple[F64, F64, float]:
    """(centroid, unit direction, spread √Σt² of the points along it) of a chain (M, 2)."""
    centre = u.mean(axis=0)
    centred = u - centre
    direction = np.linalg.svd(centred, full_matrices=False)[2][0]
    return centre, direction, float(np.sqrt(np.sum((centred @ direction) ** 2)))


def _off_vertical(undistorted: F64, vanishing: F64) -> tuple[float, float] | None:
    """(sine of the angle between an edge's direction and the direction from its centroid
    to the vertical vanishing point (homogeneous, (3,)), the edge's spread along itself);
    None when the vanishing point is the centroid."""
    centre, direction, spread = _edge_direction(undistorted)
    to_v = vanishing[:2] - centre * vanishing[2]
    norm = float(np.linalg.norm(to_v))
    if norm == 0.0:
        return None
    return (direction[0] * to_v[1] - direction[1] * to_v[0]) / norm, spread


def _vertical_residuals(problem: _Problem, vanishing: F64, kappa: float) -> F64:
    """One residual per plumb edge: `_off_vertical`'s sine of its undistorted chain, in
    units of that angle's σ from ``line_sigma_px`` point noise (an edge counting, as for
    the lens, as a few rows)."""
    out = np.zeros(len(problem.vertical_points))
    for i, pts in enumerate(problem.vertical_points):
        off = _off_vertical(problem.undistort(pts, kappa), vanishing)
        if off is not None:
            sine, spread = off
            out[i] = sine * spread / (problem.line_sigma_px * math.sqrt(len(pts) / 8.0))
    return out


def _plumb_edges(problem: _Problem, x: F64) -> tuple[F64, ...]:
    """The frame's straight edges that point at the vertical vanishing point of the fit x,
    within ``VERTICAL_EDGE_DEG``: plumb in the scene."""
    h, pitch, roll, K, kappa, _ = problem.unpack(x)
    vanishing = K @ GroundPose.from_mount(h, math.degrees(pitch), math.degrees(roll)).up
    limit = math.sin(math.radians(VERTICAL_EDGE_DEG))
    kept = []
    for pts in problem.line_points:
        off = _off_vertical(problem.undistort(pts, kappa), vanishing)
        if off is not None and abs(off[0]) <= limit:
            kept.append(pts)
    return tuple(kept)


def _straightness_px(chain: F64) -> float:
    centred = chain - chain.mean(axis=0)
    normal = np.linalg.svd(centred, full_matrices=False)[2][-1]
    return float(np.sqrt(np.mean((centred @ normal) ** 2)))


def fit_walk(
    head_px: npt.ArrayLike,
    foot_px: npt.ArrayLike,
    image_size: tuple[int, int],
    *,
    height_m: npt.ArrayLike | float | None = None,
    track: npt.ArrayLike | None = None,
    prior: HeightPrior | Sequence[HeightPrior] = PRIORS["person"],
    focal_px: float | None = None,
    principal_px: tuple[float, float] | None = None,
    K: npt.ArrayLike | None = None,
    distortion: tuple[DistortionModel, Sequence[float]] | None = None,
    fit_k1: bool | None = None,
    lines: Sequence[npt.ArrayLike] = (),
    sigma_px: float = 1.0,
    weight: npt.ArrayLike | None = None,
    split_check: bool = True,
    progress: Callable[[str], None] | None = None,
) -> WalkFit:
    """Fit a camera mount (and focal length and radial k1) to N head/foot pixel pairs.

    head_px, foot_px: (N, 2) pixels of the image as recorded (through ``distortion`` when
        given; undistorted when the caller removed the lens already).
    image_size: (w, h) px; every mark must lie inside it.
    height_m: one height for every row or (N,) per row, metres, NaN for rows of unknown
        height; None: all unknown. Rows of unknown height get one unknown height per
        ``track`` (N,) label (every row its own when None), tied to ``prior`` (one, or one per
        row; a track takes its first row's), loosely when any height is known (the known
        walker sets the scale, every other person still shapes the geometry).
    K: the full (3, 3) intrinsic matrix (any fx, fy, skew, principal point) with its
        ``distortion`` (model, coefficients), used as given. Else ``focal_px`` (square
        pixels, ``principal_px`` or the centre) or, without it, a fitted focal length under
        a weak prior on the field of view (`HFOV_PRIOR_DEG` as ±2σ).
    fit_k1: fit one radial coefficient with the pose (weak prior, monotonic to the corner).
        Default: when neither K nor focal_px is given. lines: (M_i, 2) pixel chains of edges
        straight in the scene (`app.calibration.lines`, raw pixels like the marks) that also
        constrain a fitted k1; those that
        point at the walk's vertical vanishing point (plumb edges: building corners, poles)
        constrain pitch and roll too.
    sigma_px: the marking noise of one head or foot coordinate for fewer than
        ``MIN_ROWS_FOR_NOISE`` rows (more rows fit their own); weight: (N,) ≥ 0 per row.
    split_check: add a model-error floor from fits to two halves of the rows.
    progress: told in one line what the fit is doing, at each stage and every few seconds
    of a long one (fitting the focal length to many observations takes minutes), or None.
    Raises CalibrationError with what to do when the data cannot determine the camera.
    """
    head = np.asarray(head_px, dtype=np.float64).reshape(-1, 2)
    foot = np.asarray(foot_px, dtype=np.float64).reshape(-1, 2)
    if head.shape != foot.shape:
        raise ValueError(f"head_px {head.shape} and foot_px {foot.shape} must match")
    n_all = len(head)
    w, h_img = image_size
    known = _known_heights(height_m, n_all)
    weights = np.ones(n_all) if weight is None else np.asarray(weight, float).reshape(-1)
    if weights.shape != (n_all,):
        raise ValueError(f"weight must have one value per row ({n_all}), got {weights.shape}")
    check_marks_in_image(head, foot, image_size)
    K_given = None if K is None else np.asarray(K, dtype=np.float64).reshape(3, 3)
    if K_given is None and focal_px is not None:
        cx0, cy0 = (principal_px if principal_px is not None
                    else (0.5 * (w - 1), 0.5 * (h_img - 1)))
        K_given = np.array([[focal_px, 0.0, cx0], [0.0, focal_px, cy0], [0.0, 0.0, 1.0]])
    fit_kappa = (K_given is None) if fit_k1 is None else bool(fit_k1)
    if distortion is not None and distortion[0] != "none":
        if K_given is None:
            raise ValueError("distortion needs the K it was calibrated with")
        fit_kappa = False
        coefficients = np.asarray(distortion[1], dtype=np.float64)
        head = undistort_points(head, K_given, distortion[0], coefficients)
        foot = undistort_points(foot, K_given, distortion[0], coefficients)
        lines = [undistort_points(np.asarray(p, dtype=np.float64).reshape(-1, 2), K_given,
                                  distortion[0], coefficients) for p in lines]
    usable = (np.isfinite(head).all(axis=1) & np.isfinite(foot).all(axis=1)
              & (foot[:, 1] - head[:, 1] > 2.0) & (weights > 0))
    usable &= ~np.isfinite(known) | (known > 0)
    if int(usable.sum()) < MIN_OBSERVATIONS:
        raise CalibrationError(
            f"only {int(usable.sum())} usable head/foot pairs of {n_all} (head above foot, "
            f"finite); need at least {MIN_OBSERVATIONS}. Record the walker at more places"
        )
    _check_spread(foot[usable], h_img)
    if K_given is not None:
        cx, cy = float(K_given[0, 2]), float(K_given[1, 2])
    else:
        cx, cy = (principal_px if principal_px is not None
                  else (0.5 * (w - 1), 0.5 * (h_img - 1)))
    labels = (np.arange(n_all) if track is None else np.asarray(track).reshape(-1))
    if labels.shape != (n_all,):
        raise ValueError(f"track must have one label per row ({n_all}), got {labels.shape}")
    priors = [prior] * n_all if isinstance(prior, HeightPrior) else list(prior)
    if len(priors) != n_all:
        raise ValueError(f"prior must be one HeightPrior or one per row ({n_all})")
    rows = np.flatnonzero(usable)
    row_known = known[rows]
    free_rows = ~np.isfinite(row_known)
    track_index = np.full(len(rows), -1, dtype=np.int64)
    n_tracks = 0
    prior_mean = np.zeros(0)
    prior_sigma = np.zeros(0)
    if free_rows.any():
        _, first, inverse = np.unique(labels[rows][free_rows], return_index=True,
                                      return_inverse=True)
        track_index[free_rows] = inverse
        n_tracks = len(first)
        track_priors = [priors[i] for i in rows[free_rows][first]]
        prior_mean = np.array([p.mean_m for p in track_priors])
        prior_sigma = np.array([p.sigma_m for p in track_priors])
        if (~free_rows).any():
            prior_sigma = np.maximum(prior_sigma * FREE_PRIOR_WIDENING, 0.3)
    problem = _Problem(
        head=head[rows], foot=foot[rows], row_height=row_known, track_index=track_index,
        n_tracks=n_tracks, prior_mean_m=prior_mean, prior_sigma_m=prior_sigma,
        K_fixed=K_given, cx=cx, cy=cy, fit_kappa=fit_kappa,
        radius_px=_lens_radius_px(K_given, image_size), width=w,
        s_along=np.zeros(len(rows)), s_across=1.0, weight=weights[rows],
        line_points=tuple(np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in lines),
        lens_K=None if K_given is None or _square_pixels(K_given) else K_given,
    )
    problem = _with_noise(problem, sigma_px, POSTURE_SIGMA_M)
    lower, upper = _bounds(problem, w)
    report = _Progress(progress)
    unknowns = (("focal length, " if K_given is None else "")
                + ("lens k1, " if fit_kappa else "") + "height, pitch and roll")
    report.say(f"fitting {unknowns} to {len(problem.head)} observations of "
               f"{problem.n_tracks} track{'s' if problem.n_tracks != 1 else ''}")
    robust = _robust_fit(problem, image_size, lower, upper, report)

    if problem.line_points:
        kappa0 = problem.unpack(robust.x)[4]
        straight = tuple(p for p in problem.line_points if _straightness_px(
            problem.undistort(p, kappa0)) <= LINE_STRAIGHT_PX)
        problem = replace(problem, line_points=straight)
        problem = replace(problem, vertical_points=_plumb_edges(problem, robust.x))
    n = len(rows)
    inlier = np.ones(n, dtype=bool)
    if n >= MIN_ROWS_FOR_OUTLIERS:
        r = problem.residuals(robust.x)[: 2 * n].reshape(-1, 2)
        norm = np.linalg.norm(r, axis=1)
        robust_sigma = max(1.4826 * float(np.median(np.abs(r))), 0.5)
        inlier = norm <= OUTLIER_SIGMAS * robust_sigma
        if int(inlier.sum()) < MIN_OBSERVATIONS:
            raise CalibrationError(
                f"only {int(inlier.sum())} of {n} observations agree with one camera "
                f"(the rest are over {OUTLIER_SIGMAS:.1f}σ off); check that the rows are "
                "head and foot of the same upright person, in raw image pixels")
    marking, posture = sigma_px, POSTURE_SIGMA_M
    x = robust.x
    if int(inlier.sum()) >= MIN_ROWS_FOR_NOISE:
        marking, posture = _fitted_noise(problem, x, inlier, sigma_px)
        problem = _with_noise(problem, marking, posture)
    report.say(f"refining on {int(inlier.sum())} inliers of {n}")
    # A walk too short to tell its outliers keeps the Cauchy loss that discounts them.
    loss = "soft_l1" if n >= MIN_ROWS_FOR_OUTLIERS else "cauchy"
    final, cov_full, scale = _refine(problem, x, inlier, lower, upper, loss, report)
    _check_bounds(final, lower, upper, problem, inlier, loss)

    h_cam, pitch, roll, K_fit, kappa, all_heights = problem.unpack(final)
    pose = GroundPose.from_mount(h_cam, math.degrees(pitch), math.degrees(roll))
    along, across = problem.head_error(final)
    residual = np.hypot(along, across)
    rms = float(np.sqrt(np.mean(residual[inlier] ** 2)))
    n_cam = problem.n_camera
    f = float(K_fit[0, 0])
    names, cov = _camera_covariance(problem, cov_full[:n_cam, :n_cam], f, kappa)
    k1 = kappa_to_k1(kappa, f, problem.radius_px) if fit_kappa else None
    k1_sigma = math.sqrt(max(cov[-1, -1], 0.0)) if fit_kappa else None

    from app.geometry.henet import estimate_heights_from_points

    foot_u = problem.undistort(problem.foot, kappa)
    head_u = problem.undistort(problem.head, kappa)
    measured = estimate_heights_from_points(
        foot_u, head_u, mount_geometry(image_size, K_fit, pose), method="vertical",
        sigma_px=0.0)
    distance = measured.distance_m
    _check_depth(distance[inlier])
    focal_sigma_rel = (math.sqrt(max(cov[3, 3], 0.0)) / f) if problem.K_fixed is None else 0.0

    def expand(values: F64, fill: float) -> F64:
        out = np.full((n_all, *values.shape[1:]), fill)
        out[usable] = values
        return out

    fit = WalkFit(
        height_m=h_cam, pitch_deg=math.degrees(pitch), roll_deg=math.degrees(roll),
        focal_px=f, cx=float(K_fit[0, 2]), cy=float(K_fit[1, 2]),
        focal_fitted=problem.K_fixed is None, parameters=names,
        covariance=cov, residual_px=expand(residual, math.nan),
        inlier=expand(inlier.astype(float), 0.0).astype(bool),
        object_height_m=expand(all_heights, math.nan),
        measured_height_m=expand(measured.height_m, math.nan),
        distance_m=expand(distance, math.nan), rms_px=rms,
        sigma_px=float(marking), posture_sigma_m=float(posture), k1=k1, k1_sigma=k1_sigma,
        K_matrix=K_fit.copy(), foot_undistorted_px=expand(foot_u, math.nan),
        focal_from_prior=focal_sigma_rel > FOCAL_FROM_PRIOR_REL,
        coverage=_coverage(foot_u[inlier], distance[inlier]),
        noise_scale=scale, lines_used=len(problem.line_points) if fit_kappa else 0,
        plumb_edges_used=len(problem.vertical_points),
    )
    if split_check and int(inlier.sum()) >= 2 * MIN_ROWS_FOR_OUTLIERS:
        report.say("fitting each half of the rows for the model-error floor")
        fit = _with_split_floor(fit, problem, final, inlier, lower, upper, image_size, report)
    return fit


def _camera_covariance(problem: _Problem, cov: F64, f: float, kappa: float
                       ) -> tuple[tuple[str, ...], F64]:
    """(names, covariance) of the camera's parameters in the profile's units: m, degrees,
    px and OpenCV's k1 = κ f² / R² (jointly with f, whose change moves k1 at fixed κ),
    from the fit's (h, pitch rad, roll rad[, f][, κ]) covariance."""
    names = ["height_m", "pitch_deg", "roll_deg"]
    n = cov.shape[0]
    T = np.zeros((n, n))
    T[0, 0] = 1.0
    T[1, 1] = T[2, 2] = math.degrees(1.0)
    i = 3
    if problem.K_fixed is None:
        names.append("focal_px")
        T[i, i] = 1.0
        i += 1
    if problem.fit_kappa:
        names.append("k1")
        r2 = problem.radius_px ** 2
        T[i, i] = f * f / r2
        if problem.K_fixed is None:
            T[i, 3] = 2.0 * kappa * f / r2
    out = T @ cov @ T.T
    return tuple(names), 0.5 * (out + out.T)


def _with_noise(problem: _Problem, marking_px: float, posture_m: float) -> _Problem:
    """The problem with the residuals whitened for this marking noise and posture scatter
    (of a 1.70 m person; a share of the height, so the same share of the pixel height)."""
    length = np.linalg.norm(problem.head - problem.foot, axis=1)
    px_per_m = length / _POSTURE_OF_HEIGHT_M
    s_along = np.sqrt(2.0 * marking_px ** 2 + (posture_m * px_per_m) ** 2)
    return replace(problem, s_along=s_along, s_across=math.sqrt(2.0) * marking_px)


def _fitted_noise(problem: _Problem, x: F64, inlier: Mask, given_px: float) -> tuple[float, float]:
    """(marking px, posture scatter m) the inliers' residuals show: the marking from the
    spread across the person (robust), the posture from what the spread along adds."""
    along, across = problem.head_error(x)
    a, c = along[inlier], across[inlier]
    marking = math.sqrt(float(np.median(c * c)) / 0.455 / 2.0)
    marking = float(np.clip(marking, MARKING_BOUNDS_PX[0], MARKING_BOUNDS_PX[1]))
    length = np.linalg.norm(problem.head - problem.foot, axis=1)[inlier]
    g2 = (length / _POSTURE_OF_HEIGHT_M) ** 2
    # a² ≈ 2σ_m² + σ_p² g² on average; the median of a² / 0.455 resists the odd bad row.
    excess = np.median(a * a / (2.0 * marking ** 2 + POSTURE_SIGMA_M ** 2 * g2)) / 0.455
    posture2 = ((excess * (2.0 * marking ** 2 + POSTURE_SIGMA_M ** 2 * g2) - 2.0 * marking ** 2)
                / g2)
    posture = math.sqrt(max(float(np.median(posture2)), 0.0))
    return marking, float(np.clip(posture, POSTURE_BOUNDS_M[0], POSTURE_BOUNDS_M[1]))


def _coverage(foot_u: F64, distance: F64) -> dict[str, list[float]]:
    """The image region (2nd–98th percentile box of the feet, undistorted px) and the
    depth range, m, the calibration's observations cover."""
    ok = np.isfinite(distance) & np.isfinite(foot_u).all(axis=1)
    u = np.percentile(foot_u[ok, 0], [2, 98])
    v = np.percentile(foot_u[ok, 1], [2, 98])
    d = np.percentile(distance[ok], [2, 98])
    return {"foot_u_px": [round(float(u[0]), 1), round(float(u[1]), 1)],
            "foot_v_px": [round(float(v[0]), 1), round(float(v[1]), 1)],
            "depth_m": [round(float(d[0]), 3), round(float(d[1]), 3)]}


def _with_split_floor(fit: WalkFit, problem: _Problem, x: F64, inlier: Mask, lower: F64,
                      upper: F64, image_size: tuple[int, int],
                      report: _Progress | None = None) -> WalkFit:
    """The fit with ``model_sigma_rel``: how much two fits, one to the nearer and one to
    the farther half of the rows, disagree on a person's height beyond what their own σ
    explain. A model error (a lens or a ground the model lacks, a posture that changes with
    distance) parts the near and the far fit; noise alone parts them by about their σ.

    Each half's height of a 1.70 m person at the probes (the median and the 90th-percentile
    inlier foot) is measured from the same raw pixels through that half's own lens, focal
    length and mount; d, their difference, has variance σ₁² + σ₂² (each half's covariance)
    without a model error. Counted only when d exceeds SPLIT_SIGNIFICANCE times that σ (one
    draw of a variance: without the test, noise alone would raise the floor in half the
    walks and count the fit's own σ twice); the floor is then √(d² − σ₁² − σ₂²) / 2, the
    model error each half carries, as a share of the height."""
    idx = np.flatnonzero(inlier)
    depth = fit.distance_m[fit.inlier]
    if len(depth) != len(idx) or not np.isfinite(depth).all():
        return fit
    by_depth = idx[np.argsort(depth)]
    halves = [by_depth[: len(by_depth) // 2], by_depth[len(by_depth) // 2:]]
    inl = fit.inlier & np.isfinite(fit.distance_m)
    order = np.argsort(fit.distance_m[inl])
    feet = fit.foot_undistorted_px[inl][order]
    probe = feet[[len(feet) // 2, int(0.9 * (len(feet) - 1))]]
    height = np.full(2, _POSTURE_OF_HEIGHT_M)
    head = predict_head_px(probe, height, fit.K, fit.pose)
    kappa_full = problem.unpack(x)[4]
    raw = [problem.distort(p, kappa_full) for p in (probe, head)]
    measured, variance = [], []
    for half in halves:
        mask = np.zeros(len(inlier), dtype=bool)
        mask[half] = True
        try:
            xh, cov_h, _ = _refine(problem, x, mask, lower, upper, report=report)
        except (ValueError, np.linalg.LinAlgError):
            return fit
        h, pitch, roll, K, kappa, _ = problem.unpack(xh)
        f = float(K[0, 0])
        foot_u, head_u = (problem.undistort(p, kappa) for p in raw)
        mount = (h, math.degrees(pitch), math.degrees(roll))
        est = _vertical_heights_of(foot_u, head_u, K, mount)
        names, cov = _camera_covariance(problem, cov_h[:problem.n_camera, :problem.n_camera],
                                        f, kappa)
        k1 = kappa_to_k1(kappa, f, problem.radius_px)
        sigma = calibration_height_sigma(foot_u, head_u, K, mount, cov, parameters=names,
                                         distortion_model="plumb_bob",
                                         distortion=[k1, 0.0, 0.0, 0.0, 0.0])
        measured.append(est)
        variance.append(sigma ** 2)
    d = np.abs(measured[0] - measured[1])
    s2 = variance[0] + variance[1]
    floor = np.where(d > SPLIT_SIGNIFICANCE * np.sqrt(s2),
                     np.sqrt(np.maximum(d * d - s2, 0.0)) / 2.0 / height, 0.0)
    floor = floor[np.isfinite(floor)]
    return replace(fit, model_sigma_rel=float(np.max(floor)) if floor.size else 0.0)


def _vertical_heights_of(foot_px: F64, head_px: F64, K: F64,
                         mount: tuple[float, float, float]) -> F64:
    """(N,) heights of undistorted foot/head pixels for a mount (h m, pitch, roll deg)."""
    from app.geometry.henet import estimate_heights_from_points

    pose = GroundPose.from_mount(*mount)
    return estimate_heights_from_points(foot_px, head_px, mount_geometry((1, 1), K, pose),
                                        method="vertical", sigma_px=0.0).height_m


def _known_heights(height_m: npt.ArrayLike | float | None, n: int) -> F64:
    """(n,) known heights, NaN where unknown."""
    if height_m is None:
        return np.full(n, np.nan)
    values = np.asarray(height_m, dtype=np.float64).reshape(-1)
    if values.size == 1:
        values = np.full(n, float(values[0]))
    if values.shape != (n,):
        raise ValueError(f"height_m must be one value or one per row ({n}), got {values.shape}")
    return values


def check_marks_in_image(head_px: F64, foot_px: F64, image_size: tuple[int, int]) -> None:
    """Refuse marks that cannot belong to a ``image_size`` image: outside it, or all of
    them crowded into its top-left corner (marks of a smaller image given a larger size)."""
    w, h = image_size
    pts = np.concatenate([head_px, foot_px])
    pts = pts[np.isfinite(pts).all(axis=1)]
    if not len(pts):
        return
    margin_u, margin_v = 0.02 * w + 2.0, 0.02 * h + 2.0
    out = ((pts[:, 0] < -margin_u) | (pts[:, 0] > w - 1 + margin_u)
           | (pts[:, 1] < -margin_v) | (pts[:, 1] > h - 1 + margin_v))
    umax, vmax = pts.max(axis=0)
    if out.any():
        raise CalibrationError(
            f"{int(out.sum())} of {len(pts)} head/foot points lie outside the {w}x{h} image "
            f"(up to u = {umax:.0f}, v = {vmax:.0f}): give the camera's real --image-size "
            "(the size of the frames the points were marked on)")
    fp = foot_px[np.isfinite(foot_px).all(axis=1)]
    if len(fp) >= MIN_OBSERVATIONS and umax < CROWDED_SHARE * w and fp[:, 1].max() < (
            CROWDED_SHARE * h):
        raise CalibrationError(
            f"every point lies in the top-left {100 * umax / w:.0f} % x "
            f"{100 * fp[:, 1].max() / h:.0f} % of the {w}x{h} image, feet included: the "
            f"points look marked on a smaller image (about {umax:.0f}x{vmax:.0f} or more). "
            "Give the camera's real --image-size")


def _check_spread(foot: F64, image_height: int) -> None:
    """Refuse feet that span too few rows, or that lie along one image line."""
    lo, hi = np.percentile(foot[:, 1], [10, 90])
    if hi - lo < MIN_ROW_SPAN * image_height:
        raise CalibrationError(
            f"the feet span only rows {lo:.0f}–{hi:.0f} of {image_height} (10th–90th "
            f"percentile); need {100 * MIN_ROW_SPAN:.0f} % of the image height. Walk towards "
            "and away from the camera, from near to far"
        )
    centred = foot - foot.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    if s[0] == 0 or s[1] / s[0] < MIN_FOOT_ASPECT:
        raise CalibrationError(
            "the feet lie along one line in the image, which cannot tell the camera's roll; "
            "walk across the view as well as towards the camera (e.g. a zig-zag or a loop)"
        )


def _check_depth(distance: F64) -> None:
    d = distance[np.isfinite(distance) & (distance > 0)]
    if d.size < MIN_OBSERVATIONS:
        raise CalibrationError("too few observations stand on the ground in front of the camera")
    near, far = np.percentile(d, [10, 90])
    if far / near < MIN_DEPTH_RATIO:
        raise CalibrationError(
            f"every observation is at about the same distance ({near:.1f}–{far:.1f} m); "
            f"walk from near the camera to far away (a ratio of {MIN_DEPTH_RATIO} at least)"
        )


def _bounds(problem: _Problem, width: int) -> tuple[F64, F64]:
    lo = [HEIGHT_BOUNDS_M[0], math.radians(PITCH_BOUNDS_DEG[0]), math.radians(ROLL_BOUNDS_DEG[0])]
    hi = [HEIGHT_BOUNDS_M[1], math.radians(PITCH_BOUNDS_DEG[1]), math.radians(ROLL_BOUNDS_DEG[1])]
    if problem.K_fixed is None:
        lo.append(FOCAL_BOUNDS_WIDTHS[0] * width)
        hi.append(FOCAL_BOUNDS_WIDTHS[1] * width)
    if problem.fit_kappa:
        lo.append(KAPPA_BOUNDS[0])
        hi.append(KAPPA_BOUNDS[1])
    lo += (0.2 * problem.prior_mean_m).tolist()
    hi += (5.0 * problem.prior_mean_m).tolist()
    return np.array(lo), np.array(hi)


def _starts(problem: _Problem, image_size: tuple[int, int]) -> list[F64]:
    """Closed-form starting points: angles from the vertical vanishing point for each focal
    length tried (no lens distortion), and the camera height from the median height ratio."""
    w = image_size[0]
    Ks = ([problem.K_fixed] if problem.K_fixed is not None else
          [problem.K(0.5 * w / math.tan(math.radians(a) / 2)) for a in _START_HFOV_DEG])
    v = vertical_vanishing_point(problem.head, problem.foot, float(w))
    free = problem.free
    heights = problem.row_height.copy()
    if problem.n_tracks:
        heights[free] = problem.prior_mean_m[problem.track_index[free]]
    from app.geometry.henet import estimate_heights_from_points

    starts: list[F64] = []
    for K in Ks:
        from_v = _mount_from_vanishing_point(v, K) if v is not None else None
        angles = ([from_v] if from_v is not None else []) + [(10.0, 0.0), (30.0, 0.0)]
        for pitch, roll in angles:
            pitch = float(np.clip(pitch, PITCH_BOUNDS_DEG[0] + 1, PITCH_BOUNDS_DEG[1] - 1))
            roll = float(np.clip(roll, ROLL_BOUNDS_DEG[0] + 1, ROLL_BOUNDS_DEG[1] - 1))
            unit = GroundPose.from_mount(1.0, pitch, roll)
            est = estimate_heights_from_points(
                problem.foot, problem.head, mount_geometry(image_size, K, unit),
                method="vertical", sigma_px=0.0,
            ).height_m
            ratio = heights / est
            ratio = ratio[np.isfinite(ratio) & (ratio > 0)]
            if ratio.size == 0:
                continue
            h0 = float(np.clip(np.median(ratio), HEIGHT_BOUNDS_M[0] * 1.01,
                               HEIGHT_BOUNDS_M[1] * 0.99))
            x = [h0, math.radians(pitch), math.radians(roll)]
            if problem.K_fixed is None:
                x.append(float(K[0, 0]))
            if problem.fit_kappa:
                x.append(0.0)
            x += problem.prior_mean_m.tolist()
            starts.append(np.array(x))
    if not starts:
        raise CalibrationError(
            "no camera puts these feet on the ground below the heads; check that head_v is "
            "above foot_v and that the points are raw pixels of this camera's image"
        )
    return starts


def _robust_cost(problem: _Problem, x: F64) -> float:
    r = problem.residuals(x) / LOSS_SCALE
    return float(np.sum(np.log1p(r * r)))


def _sparse(problem: _Problem) -> bool:
    """Whether the Jacobian is worth passing as sparse: many per-track height columns
    (rows of known height have none, and a walk of known heights only is dense)."""
    return problem.n_tracks > _SPARSE_TRACKS


class _Progress:
    """Progress lines for a caller's callback: each stage, and while a least-squares run
    goes on, its evaluations every ``every_s`` seconds."""

    def __init__(self, tell: Callable[[str], None] | None, every_s: float = 5.0) -> None:
        self.tell = tell
        self.every_s = every_s
        self.start = time.monotonic()
        self.stage = ""

    def say(self, stage: str) -> None:
        """A new stage: told when it is the first, or once the fit has taken a second."""
        first = not self.stage
        self.stage = stage
        elapsed = time.monotonic() - self.start
        if self.tell is not None and (first or elapsed >= 1.0):
            self.tell(f"{stage} ({elapsed:.0f} s)")

    def counting(self, func: Callable[[F64], F64]) -> Callable[[F64], F64]:
        """``func`` that reports how often it ran, at most every ``every_s`` seconds."""
        if self.tell is None:
            return func
        calls = 0
        last = time.monotonic()

        def counted(x: F64) -> F64:
            nonlocal calls, last
            calls += 1
            now = time.monotonic()
            if now - last >= self.every_s and self.tell is not None:
                last = now
                self.tell(f"{self.stage}: {calls} evaluations ({now - self.start:.0f} s)")
            return func(x)

        return counted


def _robust_fit(
    problem: _Problem, image_size: tuple[int, int], lower: F64, upper: F64,
    report: _Progress | None = None,
) -> OptimizeResult:
    """Least squares with a Cauchy loss from the best few closed-form starts."""
    report = report or _Progress(None)
    starts = sorted(_starts(problem, image_size), key=lambda x: _robust_cost(problem, x))
    sparsity = problem.sparsity() if _sparse(problem) else None
    best: OptimizeResult | None = None
    tried = starts[:3]
    for k, x0 in enumerate(tried, start=1):
        x0 = np.clip(x0, lower + 1e-9 * (upper - lower), upper - 1e-9 * (upper - lower))
        report.say(f"robust fit from start {k} of {len(tried)}")
        res = least_squares(
            report.counting(problem.residuals), x0, bounds=(lower, upper), loss="cauchy",
            f_scale=LOSS_SCALE,
            x_scale="jac", jac_sparsity=sparsity, max_nfev=200 * len(x0),
        )
        if best is None or res.cost < best.cost:
            best = res
    assert best is not None
    return best


def _refine(
    problem: _Problem, x0: F64, inlier: Mask, lower: F64, upper: F64, loss: str = "soft_l1",
    report: _Progress | None = None,
) -> tuple[F64, F64, float]:
    """Soft-L1 (or ``loss``) least squares on the inliers; returns x (of the whole problem:
    tracks with no inlier keep their heights), the covariance (P, P) of the inliers'
    parameters and the
    variance of the whitened residuals it is scaled by (1 when the noise model is right)."""
    sub, keep_tracks = _subset(problem, inlier)
    n_cam = problem.n_camera
    x_sub = np.concatenate([x0[:n_cam], x0[n_cam:][keep_tracks]])
    lo = np.concatenate([lower[:n_cam], lower[n_cam:][keep_tracks]])
    hi = np.concatenate([upper[:n_cam], upper[n_cam:][keep_tracks]])
    x_sub = np.clip(x_sub, lo + 1e-12 * (hi - lo), hi - 1e-12 * (hi - lo))
    sparsity = sub.sparsity() if _sparse(sub) else None
    residuals = sub.residuals if report is None else report.counting(sub.residuals)
    res = least_squares(residuals, x_sub, bounds=(lo, hi), x_scale="jac", loss=loss,
                        f_scale=SOFT_L1_SCALE if loss == "soft_l1" else LOSS_SCALE,
                        jac_sparsity=sparsity, max_nfev=100 * len(x_sub))
    J = res.jac.toarray() if hasattr(res.jac, "toarray") else np.asarray(res.jac)
    n_data = 2 * len(sub.head)
    dof = max(n_data - len(res.x), 1)
    data = res.fun[:n_data]
    scale = float(data @ data) / dof
    cov = _sandwich_covariance(sub, J, np.asarray(res.fun, dtype=np.float64), loss,
                               SOFT_L1_SCALE if loss == "soft_l1" else LOSS_SCALE)
    x = np.asarray(res.x, dtype=np.float64)
    full = x0.copy()
    full[:n_cam] = x[:n_cam]
    full[n_cam:][keep_tracks] = x[n_cam:]
    return full, cov, scale


def _sandwich_covariance(problem: _Problem, J_loss: F64, r: F64, loss: str, c: float) -> F64:
    """The robust (sandwich) covariance A⁻¹ B A⁻¹ of a fit with a soft-L1 or Cauchy loss.

    J_loss: scipy's Jacobian at the solution, scaled per residual for the loss (its JᵀJ is
    the cost's Gauss-Newton Hessian); r: the whitened residuals. With z = (r / c)², ψ the
    loss's influence and ψ' its slope: A = Σ ψ'(r) ∇r ∇rᵀ (the cost's curvature) and, for
    the observations, B = Σ (ψ(r) / (1 − h))² ∇r ∇rᵀ (the spread their actual residuals
    give the gradient, each corrected for its leverage h): the noise's real size enters
    through the residuals,
    not through a variance factor, and rows the loss discounts count as much as it lets
    them. Priors (track heights, lens) count as information: B gets their A terms.
    """
    z = (r / c) ** 2
    if loss == "soft_l1":
        rho1, slope = (1.0 + z) ** -0.5, (1.0 + z) ** -1.5
    else:  # cauchy
        rho1, slope = 1.0 / (1.0 + z), (1.0 - z) / (1.0 + z) ** 2
    eps = np.finfo(float).eps
    # scipy scales each row by sqrt(max(ψ', eps)); undone, the plain Jacobian.
    J = J_loss / np.sqrt(np.maximum(slope, eps))[:, None]
    slope = np.maximum(slope, 0.0)
    psi = r * rho1
    n_data = 2 * len(problem.head)
    n_lines = problem.n_edge_rows
    data = np.zeros(len(r), dtype=bool)
    data[:n_data] = True
    if n_lines:
        data[len(r) - n_lines:] = True
    A = J.T @ (slope[:, None] * J)
    # Columns scaled to unit norm before the inverse: the parameters' units differ by many
    # orders (pitch in radians, focal in px), and pinv's cut-off, relative to the largest
    # eigenvalue, otherwise zeroes a poorly determined focal length's direction.
    norms = np.sqrt(np.diag(A))
    norms = np.where(norms > 0, norms, 1.0)
    A_inv = np.linalg.pinv(A / np.outer(norms, norms))
    # Each observation's leverage h = ψ' ∇rᵀ A⁻¹ ∇r: a residual the fit leans on is smaller
    # than its noise by about (1 − h), so the spread is read from ψ / (1 − h) (the HC3,
    # jackknife-like, sandwich): without it a walk of 10–30 rows and five or six unknowns
    # states too small a σ for its camera height, pitch and k1.
    leverage = np.clip(slope[data] * _quadratic_rows(J[data] / norms, A_inv, problem.n_camera),
                       0.0, MAX_LEVERAGE)
    B = J[data].T @ (((psi[data] / (1.0 - leverage)) ** 2)[:, None] * J[data])
    B += J[~data].T @ (slope[~data][:, None] * J[~data])
    cov = A_inv @ (B / np.outer(norms, norms)) @ A_inv / np.outer(norms, norms)
    return np.asarray(0.5 * (cov + cov.T), dtype=np.float64)


def _quadratic_rows(J: F64, M: F64, n_camera: int) -> F64:
    """(N,) jᵢᵀ M jᵢ of each row of J (N, P) whose columns past ``n_camera`` (the tracks'
    heights) hold at most one non-zero per row, as an observation's do: O(N · n_camera²)
    however many tracks a video gives."""
    cam = J[:, :n_camera]
    out = np.einsum("ij,jk,ik->i", cam, M[:n_camera, :n_camera], cam)
    if J.shape[1] > n_camera:
        tracks = J[:, n_camera:]
        t = np.argmax(np.abs(tracks), axis=1)
        jt = tracks[np.arange(len(J)), t]
        col = n_camera + t
        out += 2.0 * jt * np.einsum("ij,ji->i", cam, M[:n_camera, col])
        out += jt * jt * M[col, col]
    return np.asarray(out, dtype=np.float64)


def _subset(problem: _Problem, rows: Mask) -> tuple[_Problem, I64]:
    """The problem on some rows, and which of its track heights they keep."""
    t = problem.track_index[rows]
    tracks, index = np.unique(t[t >= 0], return_inverse=True)
    new_index = np.full(len(t), -1, dtype=np.int64)
    new_index[t >= 0] = index
    return replace(
        problem, head=problem.head[rows], foot=problem.foot[rows],
        row_height=problem.row_height[rows], track_index=new_index, n_tracks=len(tracks),
        prior_mean_m=problem.prior_mean_m[tracks], prior_sigma_m=problem.prior_sigma_m[tracks],
        s_along=problem.s_along[rows], weight=problem.weight[rows],
    ), np.asarray(tracks, dtype=np.int64)


def _pull_beyond_sigmas(problem: _Problem, x: F64, inlier: Mask, i: int, lower: F64,
                        upper: F64, loss: str) -> float:
    """How hard, in standard deviations, the observations pull parameter ``i`` beyond the
    bound it rests on: the robust score test z = Σ ψ(rⱼ) ∂rⱼ/∂xᵢ / √(Σ ψ(rⱼ)² (∂rⱼ/∂xᵢ)²)
    over the inliers' residuals, ψ the fit's loss's influence (so rows the loss discounts
    pull as little as they weigh); positive when the pull points out of the box."""
    sub, keep = _subset(problem, inlier)
    xs = np.concatenate([x[:problem.n_camera], x[problem.n_camera:][keep]])
    step = 1e-6 * (upper[i] - lower[i])
    up, down = xs.copy(), xs.copy()
    up[i] += step
    down[i] -= step
    r = sub.residuals(xs)
    d = (sub.residuals(up) - sub.residuals(down)) / (2.0 * step)
    c = SOFT_L1_SCALE if loss == "soft_l1" else LOSS_SCALE
    z = (r / c) ** 2
    psi = r * ((1.0 + z) ** -0.5 if loss == "soft_l1" else 1.0 / (1.0 + z))
    spread = float(np.sqrt(np.sum((psi * d) ** 2)))
    if spread <= 0:
        return 0.0
    # The cost falls along −Σ ψ ∂r: that direction, against the bound's side.
    descent = -float(psi @ d) / spread
    at_lower = x[i] - lower[i] < upper[i] - x[i]
    return -descent if at_lower else descent


def _check_bounds(x: F64, lower: F64, upper: F64, problem: _Problem, inlier: Mask,
                  loss: str) -> None:
    names = ["camera height", "pitch", "roll"] + (["focal length"] if problem.K_fixed is None
                                                 else []) + (["k1"] if problem.fit_kappa else [])
    span = upper[: problem.n_camera] - lower[: problem.n_camera]
    at = [name for i, name in enumerate(names)
          if min(x[i] - lower[i], upper[i] - x[i]) < 1e-4 * span[i]]
    if "k1" in at and _pull_beyond_sigmas(problem, x, inlier, problem.n_camera - 1, lower,
                                          upper, loss) <= BOUND_PULL_SIGMAS:
        # A lens near the limit of monotonic that the data do not push past it: physical.
        at.remove("k1")
    if "k1" in at:
        raise CalibrationError(
            "the fitted lens distortion k1 is not physical (the image would fold before its "
            "corner): the observations do not fit one lens. Check that the rows are raw "
            "pixels of this camera, or give --intrinsics from a chessboard")
    if at:
        raise CalibrationError(
            f"the fit ended on the bound of its {', '.join(at)}: the observations do not "
            "describe an upright person on flat ground seen by this camera. Check the "
            "columns (head above foot), the image size and --height-m"
        )


def fit_calibration(fit: WalkFit) -> FittedCalibration:
    """The fit's parameters, joint covariance, model floor and covered region, as a profile
    stores them and HE-Net's uncertainty reads them."""
    c = fit.coverage
    coverage = None if len(c) < 3 else Coverage(
        (c["foot_u_px"][0], c["foot_u_px"][1]), (c["foot_v_px"][0], c["foot_v_px"][1]),
        (c["depth_m"][0], c["depth_m"][1]))
    return FittedCalibration(fit.parameters, fit.covariance, fit.model_sigma_rel, coverage)


def fit_geometry(fit: WalkFit, image_size: tuple[int, int]) -> CameraGeometry:
    """The camera the fit describes, as a profile written from it compiles: K, the fitted
    lens (plumb_bob k1) and mount, with its calibration (`fit_calibration`)."""
    lens = np.array([fit.k1 or 0.0, 0.0, 0.0, 0.0, 0.0])
    return replace(mount_geometry(image_size, fit.K, fit.pose),
                   distortion_model="plumb_bob" if fit.k1 else "none",
                   distortion=lens if fit.k1 else np.zeros(0),
                   calibration=fit_calibration(fit))


def reference_sigma_m(fit: WalkFit, image_size: tuple[int, int], foot_px: F64,
                      height_m: float = 1.70) -> tuple[float, float]:
    """(distance m, calibration σ m) of a ``height_m`` person standing on the undistorted
    ``foot_px`` (2,): the fit's joint covariance (mount, focal length and k1) and its
    model-error term, as HE-Net gives it for a camera with this calibration."""
    foot = np.asarray(foot_px, dtype=np.float64).reshape(1, 2)
    head = predict_head_px(foot, np.array([height_m]), fit.K, fit.pose)
    from app.geometry.henet import estimate_heights_from_points

    distance = estimate_heights_from_points(
        foot, head, mount_geometry(image_size, fit.K, fit.pose), method="vertical",
        sigma_px=0.0).distance_m
    sigma = fitted_height_sigma(foot, head, np.array([height_m]), distance,
                                fit_geometry(fit, image_size))
    return float(distance[0]), float(sigma[0])


def fitted_hfov_deg(fit: WalkFit, image_size: tuple[int, int]) -> float:
    """The horizontal field of view, degrees, of the fit's focal length."""
    return float(np.degrees(2.0 * np.arctan(0.5 * image_size[0] / fit.focal_px)))

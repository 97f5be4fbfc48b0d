"""A camera from people walking through the scene: head and foot pixels -> mount and focal.

Model (camera coordinates x right, y down, z forward; the mount as `GroundPose.from_mount`):
the foot pixel's ray r_f = K⁻¹(u_f, v_f, 1)ᵀ meets the ground ``up · X = −h`` at
X_f = h · r_f / (−up · r_f); the head stands ``H`` metres above it, X_h = X_f + H · up, and is
seen at K · X_h. The residual of an observation is that predicted head minus the observed
head, in pixels. Unknowns: the camera height h, pitch and roll, and the focal length f when
no intrinsics are given (square pixels, principal point at the image centre).

Heights: each observation's H is known (a reference walker), or the class prior holds
(person 1.70 ± 0.07 m): then every track (every row when there is no track column) has its
own height, a nuisance parameter tied to the prior by the residual (H_t − μ) / σ_H. The
absolute scale comes from the known heights or the prior's mean; the angles and the focal
length come from how the head–foot lines converge (the vertical vanishing point) and how
their pixel length changes along the image.

The fit: scipy's trust-region least squares with a Cauchy loss on residuals whitened by
σ_px (head and foot noise: √2 · σ_px on the predicted-minus-observed head), started from a
closed form: the vertical vanishing point, found by RANSAC over the head–foot lines, gives
the ground normal for each focal length tried (one when f is known, a sweep of fields of
view otherwise), and the median height ratio gives h. Observations whose residual exceeds
``OUTLIER_SIGMAS`` robust standard deviations are marked as outliers and the parameters
refitted on the inliers with a plain squared loss, whose Jacobian gives the covariance
(scaled by the residuals' own variance, so noisier data reports larger σ).

A focal length is not observable from a level camera (the head–foot lines are parallel and
every focal length explains them), nor a roll from feet on one image line; such data is
refused with what to do, as is too little of it, too little spread in rows or depth, and a
fit that ends on its bounds.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.optimize import OptimizeResult, least_squares
from scipy.sparse import lil_matrix

from app.calibration.chessboard import CalibrationError
from app.core.types import F64, I64, Mask
from app.geometry.pose import GroundPose
from app.geometry.uncertainty import calibration_height_sigma, mount_geometry

MIN_OBSERVATIONS = 5
# A 2-D head residual longer than this many robust standard deviations of one coordinate
# marks an outlier (a χ²₂ tail of 4e-6 for Gaussian noise: detector noise is heavier-tailed).
OUTLIER_SIGMAS = 5.0
# Cauchy loss scale in standard deviations: residuals well beyond it barely pull.
LOSS_SCALE = 2.0
# Refusals: feet must span this share of the image rows, distances this ratio (p90 / p10),
# and the second principal axis of the feet this share of the first (else roll is unseen).
MIN_ROW_SPAN = 0.10
MIN_DEPTH_RATIO = 1.15
MIN_FOOT_ASPECT = 0.03
# A focal length whose σ exceeds this share of it is not determined by the data.
MAX_FOCAL_REL_SIGMA = 0.15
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
    per-coordinate noise the residuals show.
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

    @property
    def sigma(self) -> dict[str, float]:
        """1-σ of each fitted parameter, in its unit."""
        return {n: float(math.sqrt(max(self.covariance[i, i], 0.0)))
                for i, n in enumerate(self.parameters)}

    @property
    def K(self) -> F64:  # noqa: N802 - the field's name for it
        """(3, 3) the fitted intrinsic matrix."""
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


@dataclass(frozen=True)
class _Problem:
    """What the residual function needs; x = [h, pitch rad, roll rad, (f), (heights)]."""

    head: F64
    foot: F64
    known_height: F64 | None
    track_index: I64
    n_tracks: int
    prior_mean_m: F64
    prior_sigma_m: F64
    cx: float
    cy: float
    focal_px: float | None
    sigma_obs: float
    weight: F64

    @property
    def n_camera(self) -> int:
        return 3 if self.focal_px is not None else 4

    def unpack(self, x: F64) -> tuple[float, float, float, float, F64]:
        h, pitch, roll = float(x[0]), float(x[1]), float(x[2])
        f = self.focal_px if self.focal_px is not None else float(x[3])
        if self.known_height is not None:
            heights = self.known_height
        else:
            heights = x[self.n_camera:][self.track_index]
        return h, pitch, roll, f, heights

    def K(self, f: float) -> F64:  # noqa: N802
        return np.array([[f, 0.0, self.cx], [0.0, f, self.cy], [0.0, 0.0, 1.0]])

    def residuals(self, x: F64) -> F64:
        h, pitch, roll, f, heights = self.unpack(x)
        pose = GroundPose.from_mount(h, math.degrees(pitch), math.degrees(roll))
        predicted = predict_head_px(self.foot, heights, self.K(f), pose)
        r = ((predicted - self.head) / self.sigma_obs * self.weight[:, None]).ravel()
        if self.known_height is None:
            prior = (x[self.n_camera:] - self.prior_mean_m) / self.prior_sigma_m
            r = np.concatenate([r, prior])
        return np.asarray(r, dtype=np.float64)

    def sparsity(self) -> lil_matrix:
        """Which parameters each residual depends on (camera: all; heights: their rows).
        Only used with per-track heights (known heights have no such columns)."""
        n = len(self.head)
        rows = 2 * n + (self.n_tracks if self.known_height is None else 0)
        cols = self.n_camera + (self.n_tracks if self.known_height is None else 0)
        s = lil_matrix((rows, cols), dtype=int)
        s[: 2 * n, : self.n_camera] = 1
        for i, t in enumerate(self.track_index.tolist()):
            s[2 * i, self.n_camera + t] = 1
            s[2 * i + 1, self.n_camera + t] = 1
        for t in range(self.n_tracks):
            s[2 * n + t, self.n_camera + t] = 1
        return s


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
    sigma_px: float = 1.0,
    weight: npt.ArrayLike | None = None,
    progress: Callable[[str], None] | None = None,
) -> WalkFit:
    """Fit a camera mount (and focal length) to N head/foot pixel pairs.

    head_px, foot_px: (N, 2) undistorted pixels. image_size: (w, h) px.
    height_m: one height for every row or (N,) per row, metres; None: ``prior`` (one, or
        one per row) with one unknown height per ``track`` (N,) label (every row its own
        when None); a track takes the prior of its first row.
    focal_px: known focal length (None: fitted); principal_px: (cx, cy), default the centre.
    sigma_px: the expected noise of one head or foot coordinate; weight: (N,) ≥ 0 per row.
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
    usable = (np.isfinite(head).all(axis=1) & np.isfinite(foot).all(axis=1)
              & (foot[:, 1] - head[:, 1] > 2.0) & (weights > 0))
    if known is not None:
        usable &= np.isfinite(known) & (known > 0)
    if int(usable.sum()) < MIN_OBSERVATIONS:
        raise CalibrationError(
            f"only {int(usable.sum())} usable head/foot pairs of {n_all} (head above foot, "
            f"finite); need at least {MIN_OBSERVATIONS}. Record the walker at more places"
        )
    _check_spread(foot[usable], h_img)
    cx, cy = principal_px if principal_px is not None else (0.5 * (w - 1), 0.5 * (h_img - 1))
    labels = (np.arange(n_all) if track is None else np.asarray(track).reshape(-1))
    if labels.shape != (n_all,):
        raise ValueError(f"track must have one label per row ({n_all}), got {labels.shape}")
    _, first, track_index = np.unique(labels[usable], return_index=True, return_inverse=True)
    priors = [prior] * n_all if isinstance(prior, HeightPrior) else list(prior)
    if len(priors) != n_all:
        raise ValueError(f"prior must be one HeightPrior or one per row ({n_all})")
    track_priors = [priors[i] for i in np.flatnonzero(usable)[first]]
    problem = _Problem(
        head=head[usable], foot=foot[usable],
        known_height=None if known is None else known[usable],
        track_index=track_index.astype(np.int64), n_tracks=len(first),
        prior_mean_m=np.array([p.mean_m for p in track_priors]),
        prior_sigma_m=np.array([p.sigma_m for p in track_priors]), cx=cx, cy=cy,
        focal_px=focal_px, sigma_obs=math.sqrt(2.0) * sigma_px,
        weight=weights[usable],
    )
    lower, upper = _bounds(problem, w)
    report = _Progress(progress)
    unknowns = ("focal length, " if focal_px is None else "") + "height, pitch and roll"
    report.say(f"fitting {unknowns} to {len(problem.head)} observations of "
               f"{problem.n_tracks} track{'s' if problem.n_tracks != 1 else ''}")
    robust = _robust_fit(problem, image_size, lower, upper, report)

    raw = problem.residuals(robust.x)[: 2 * len(problem.head)].reshape(-1, 2)
    raw = raw * problem.sigma_obs / np.maximum(problem.weight, 1e-12)[:, None]
    norm_px = np.linalg.norm(raw, axis=1)
    robust_sigma = max(1.4826 * float(np.median(np.abs(raw))), 0.5 * sigma_px)
    inlier = norm_px <= OUTLIER_SIGMAS * robust_sigma
    if int(inlier.sum()) < MIN_OBSERVATIONS:
        raise CalibrationError(
            f"only {int(inlier.sum())} of {len(inlier)} observations agree with one camera "
            f"(the rest are over {OUTLIER_SIGMAS:.1f}σ off); check that the rows are head "
            "and foot of the same upright person, in raw image pixels"
        )
    report.say(f"refining on {int(inlier.sum())} inliers of {len(inlier)}")
    final, cov_full = _refine(problem, robust.x, inlier, lower, upper, report)
    _check_bounds(final, lower, upper, problem)

    h_cam, pitch, roll, f, all_heights = problem.unpack(final)
    pose = GroundPose.from_mount(h_cam, math.degrees(pitch), math.degrees(roll))
    K = problem.K(f)
    predicted = predict_head_px(problem.foot, all_heights, K, pose)
    residual = np.linalg.norm(predicted - problem.head, axis=1)
    rms = float(np.sqrt(np.mean(residual[inlier] ** 2)))
    n_cam = problem.n_camera
    to_units = np.array([1.0, math.degrees(1.0), math.degrees(1.0), 1.0][:n_cam])
    cov = cov_full[:n_cam, :n_cam] * np.outer(to_units, to_units)
    cov = 0.5 * (cov + cov.T)
    names = ("height_m", "pitch_deg", "roll_deg", "focal_px")[:n_cam]

    from app.geometry.henet import estimate_heights_from_points

    measured = estimate_heights_from_points(
        problem.foot, problem.head, mount_geometry(image_size, K, pose),
        method="vertical", sigma_px=0.0,
    )
    distance = measured.distance_m
    _check_depth(distance[inlier])
    if focal_px is None:
        rel = math.sqrt(max(cov[3, 3], 0.0)) / f
        if rel > MAX_FOCAL_REL_SIGMA:
            raise CalibrationError(
                f"the focal length is not determined by these observations (f = {f:.0f} px "
                f"± {100 * rel:.0f} %): the camera is nearly level (pitch {math.degrees(pitch):.1f}"
                "°), so its head–foot lines are parallel for every focal length. Give "
                "--hfov-deg, --focal-px, --focal-mm with --sensor-width-mm, or --intrinsics"
            )

    def expand(values: F64, fill: float) -> F64:
        out = np.full(n_all, fill)
        out[usable] = values
        return out

    return WalkFit(
        height_m=h_cam, pitch_deg=math.degrees(pitch), roll_deg=math.degrees(roll),
        focal_px=f, cx=cx, cy=cy, focal_fitted=focal_px is None, parameters=names,
        covariance=cov, residual_px=expand(residual, math.nan),
        inlier=expand(inlier.astype(float), 0.0).astype(bool),
        object_height_m=expand(all_heights, math.nan),
        measured_height_m=expand(measured.height_m, math.nan),
        distance_m=expand(distance, math.nan), rms_px=rms,
        # The head residual carries head and foot noise in both coordinates: |r|² ≈ 4σ².
        sigma_px=float(np.sqrt(np.mean(residual[inlier] ** 2) / 4.0)),
    )


def _known_heights(height_m: npt.ArrayLike | float | None, n: int) -> F64 | None:
    if height_m is None:
        return None
    values = np.asarray(height_m, dtype=np.float64).reshape(-1)
    if values.size == 1:
        values = np.full(n, float(values[0]))
    if values.shape != (n,):
        raise ValueError(f"height_m must be one value or one per row ({n}), got {values.shape}")
    return values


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
    if problem.focal_px is None:
        lo.append(FOCAL_BOUNDS_WIDTHS[0] * width)
        hi.append(FOCAL_BOUNDS_WIDTHS[1] * width)
    if problem.known_height is None:
        lo += (0.2 * problem.prior_mean_m).tolist()
        hi += (5.0 * problem.prior_mean_m).tolist()
    return np.array(lo), np.array(hi)


def _starts(problem: _Problem, image_size: tuple[int, int]) -> list[F64]:
    """Closed-form starting points: angles from the vertical vanishing point for each focal
    length tried, and the camera height from the median height ratio."""
    w = image_size[0]
    focals = ([problem.focal_px] if problem.focal_px is not None else
              [0.5 * w / math.tan(math.radians(a) / 2) for a in _START_HFOV_DEG])
    v = vertical_vanishing_point(problem.head, problem.foot, float(w))
    heights = (problem.known_height if problem.known_height is not None
               else problem.prior_mean_m[problem.track_index])
    from app.geometry.henet import estimate_heights_from_points

    starts: list[F64] = []
    for f in focals:
        K = problem.K(f)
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
            if problem.focal_px is None:
                x.append(f)
            if problem.known_height is None:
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
    """Whether the Jacobian is worth passing as sparse: many per-track heights (known
    heights have no such columns, and then every column is dense)."""
    return problem.known_height is None and problem.n_tracks > _SPARSE_TRACKS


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
    problem: _Problem, x0: F64, inlier: Mask, lower: F64, upper: F64,
    report: _Progress | None = None,
) -> tuple[F64, F64]:
    """Plain least squares on the inliers; returns x (of the whole problem: tracks with no
    inlier keep their robust heights) and the covariance (P, P) of the inliers' parameters.

    The covariance is (JᵀJ)⁻¹ scaled by the variance of the whitened residuals.
    """
    sub = _subset(problem, inlier)
    keep_tracks = np.unique(problem.track_index[inlier])
    n_cam = problem.n_camera
    if problem.known_height is None:
        x_sub = np.concatenate([x0[:n_cam], x0[n_cam:][keep_tracks]])
        lo = np.concatenate([lower[:n_cam], lower[n_cam:][keep_tracks]])
        hi = np.concatenate([upper[:n_cam], upper[n_cam:][keep_tracks]])
    else:
        x_sub, lo, hi = x0.copy(), lower, upper
    x_sub = np.clip(x_sub, lo, hi)
    sparsity = sub.sparsity() if _sparse(sub) else None
    residuals = sub.residuals if report is None else report.counting(sub.residuals)
    res = least_squares(residuals, x_sub, bounds=(lo, hi), x_scale="jac",
                        jac_sparsity=sparsity, max_nfev=100 * len(x_sub))
    J = res.jac.toarray() if hasattr(res.jac, "toarray") else np.asarray(res.jac)
    dof = max(len(res.fun) - len(res.x), 1)
    scale = float(res.fun @ res.fun) / dof
    # Columns scaled to unit norm before the inverse: the parameters' units differ by many
    # orders (pitch in radians, focal in px), and pinv's cut-off, relative to the largest
    # eigenvalue, otherwise zeroes a poorly determined focal length's direction and reports
    # it as known to 1e-7 px (on vtest.avi: f = 7219 "± 0.0" px, really undetermined).
    norms = np.linalg.norm(J, axis=0)
    norms = np.where(norms > 0, norms, 1.0)
    Js = J / norms
    cov = np.linalg.pinv(Js.T @ Js) / np.outer(norms, norms) * scale
    x = np.asarray(res.x, dtype=np.float64)
    if problem.known_height is None:
        full = x0.copy()
        full[:n_cam] = x[:n_cam]
        full[n_cam:][keep_tracks] = x[n_cam:]
        x_out = full
    else:
        x_out = x
    return x_out, cov


def _subset(problem: _Problem, rows: Mask) -> _Problem:
    tracks, index = np.unique(problem.track_index[rows], return_inverse=True)
    return _Problem(
        head=problem.head[rows], foot=problem.foot[rows],
        known_height=None if problem.known_height is None else problem.known_height[rows],
        track_index=index.astype(np.int64), n_tracks=len(tracks),
        prior_mean_m=problem.prior_mean_m[tracks], prior_sigma_m=problem.prior_sigma_m[tracks],
        cx=problem.cx, cy=problem.cy, focal_px=problem.focal_px, sigma_obs=problem.sigma_obs,
        weight=problem.weight[rows],
    )


def _check_bounds(x: F64, lower: F64, upper: F64, problem: _Problem) -> None:
    names = ["camera height", "pitch", "roll", "focal length"][: problem.n_camera]
    span = upper[: problem.n_camera] - lower[: problem.n_camera]
    at = [name for i, name in enumerate(names)
          if min(x[i] - lower[i], upper[i] - x[i]) < 1e-4 * span[i]]
    if at:
        raise CalibrationError(
            f"the fit ended on the bound of its {', '.join(at)}: the observations do not "
            "describe an upright person on flat ground seen by this camera. Check the "
            "columns (head above foot), the image size and --height-m"
        )


def reference_sigma_m(fit: WalkFit, image_size: tuple[int, int], foot_px: F64,
                      height_m: float = 1.70) -> tuple[float, float]:
    """(distance m, calibration σ m) of a ``height_m`` person standing on ``foot_px`` (2,)."""
    foot = np.asarray(foot_px, dtype=np.float64).reshape(1, 2)
    head = predict_head_px(foot, np.array([height_m]), fit.K, fit.pose)
    sigma = calibration_height_sigma(foot, head, image_size, fit.K,
                                     (fit.height_m, fit.pitch_deg, fit.roll_deg), fit.covariance)
    from app.geometry.henet import estimate_heights_from_points

    distance = estimate_heights_from_points(
        foot, head, mount_geometry(image_size, fit.K, fit.pose), method="vertical",
        sigma_px=0.0).distance_m
    return float(distance[0]), float(sigma[0])


#: Horizontal fields of view, degrees, of the lenses fixed cameras carry (telephoto
#: surveillance to fisheye-free wide angle). A fitted focal length outside them is more
#: likely a fit that traded the focal length for the distance than a real lens.
LENS_HFOV_DEG = (15.0, 120.0)


def fitted_hfov_deg(fit: WalkFit, image_size: tuple[int, int]) -> float:
    """The horizontal field of view, degrees, of the fit's focal length."""
    return float(np.degrees(2.0 * np.arctan(0.5 * image_size[0] / fit.focal_px)))


def verdict(fit: WalkFit, image_size: tuple[int, int], foot_px: F64) -> tuple[str, str]:
    """(word, sentence): how well the fit is determined, from the calibration σ of a 1.70 m
    person at the median and the 90th-percentile distance of the inlier feet (N, 2):
    ``well determined`` (≤ 1 % far away), ``usable`` (≤ 3 %) or ``weak``; ``doubtful`` when
    the focal length was fitted to a field of view outside ``LENS_HFOV_DEG``.

    Why the last: on a real surveillance clip (OpenCV's vtest.avi, whose ground is a grass
    bank below a road, not one plane) the fit chose a 6° lens with people 130-190 m away at
    1.8 px RMS, and the σ alone called it well determined. Precision is not accuracy: the
    heights it was fitted to come out right, the distances do not."""
    inl = fit.inlier & np.isfinite(fit.distance_m)
    order = np.argsort(fit.distance_m[inl])
    feet = foot_px[inl][order]
    near, sig_near = reference_sigma_m(fit, image_size, feet[len(feet) // 2])
    far, sig_far = reference_sigma_m(fit, image_size, feet[int(0.9 * (len(feet) - 1))])
    rel = sig_far / 1.70
    word = "well determined" if rel <= 0.01 else "usable" if rel <= 0.03 else "weak"
    advice = ("" if word == "well determined" else
              "; walk more of the scene, near and far and across, for a better one")
    hfov = fitted_hfov_deg(fit, image_size)
    if fit.focal_fitted and not LENS_HFOV_DEG[0] <= hfov <= LENS_HFOV_DEG[1]:
        word = "doubtful"
        advice = (f"; but the fitted focal length is a {hfov:.0f}° lens (fixed cameras carry "
                  f"{LENS_HFOV_DEG[0]:.0f}-{LENS_HFOV_DEG[1]:.0f}°): give the lens with "
                  "--hfov-deg, --focal-mm or --intrinsics, or check that the ground is one "
                  "plane")
    return word, (f"{word}: a 1.70 m person reads ± {100 * sig_near:.1f} cm from the "
                  f"calibration at {near:.1f} m and ± {100 * sig_far:.1f} cm at {far:.1f} m"
                  f"{advice}")


def format_walk_report(fit: WalkFit, image_size: tuple[int, int], foot_px: F64) -> str:
    """Parameters ± 1σ, RMS residual, inliers and a one-line verdict, for the CLI.

    foot_px: (N, 2) the undistorted feet given to the fit (for the verdict's distances).
    """
    s = fit.sigma
    lines = [
        f"camera height {fit.height_m:.3f} ± {s['height_m']:.3f} m",
        f"pitch         {fit.pitch_deg:.2f} ± {s['pitch_deg']:.2f}° (down)",
        f"roll          {fit.roll_deg:.2f} ± {s['roll_deg']:.2f}°",
        (f"focal length  {fit.focal_px:.1f} ± {s['focal_px']:.1f} px (fitted)" if fit.focal_fitted
         else f"focal length  {fit.focal_px:.1f} px (given)"),
        f"RMS residual  {fit.rms_px:.2f} px on the head over inliers "
        f"(noise ≈ {fit.sigma_px:.2f} px per coordinate)",
        f"inliers       {int(fit.inlier.sum())}/{len(fit.inlier)}",
    ]
    lines.append(f"verdict       {verdict(fit, image_size, foot_px)[1]}")
    return "\n".join(lines)

"""How a camera's calibration uncertainty carries into the heights measured with it.

A fitted calibration (`FittedCalibration`) comes with the covariance Σ (P, P) of its
parameters: the mount (height m, pitch and roll degrees) and, when they were fitted, the
focal length (px) and the lens's radial k1 (OpenCV's, normalised coordinates). A height
measured with that camera (method ``vertical``) moves with all of them, jointly: a fitted
k1 is strongly correlated with the pitch and the focal length, and its part of a height's
error partly cancels theirs. To first order the variance is J Σ Jᵀ, where J (N, P) holds
each height's derivatives at the *raw* pixels the object was seen at: exactly height /
camera height for the camera height, central differences for the others (the focal length
and k1 move the undistorted pixels too, through the lens model).

On top of that, a model-error term (`model_height_sigma`): the fit's split-half floor,
growing where an object stands outside the region the calibration covered
(`app.geometry.calibrated`). This is the calibration part of a height's σ; the pixel part
(HE-Net's) is independent of it, so the two add in squares.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from app.core.types import F64
from app.geometry.calibrated import EXTRAPOLATION_REL, FittedCalibration
from app.geometry.camera import CameraGeometry, DistortionModel, distort_points, undistort_points
from app.geometry.pose import GroundPose
from app.geometry.vertical import vertical_heights

MOUNT_PARAMETERS: tuple[str, ...] = ("height_m", "pitch_deg", "roll_deg", "focal_px")
# Central-difference steps: degrees for the angles, a share of f for the focal length, and
# an absolute step of k1.
_ANGLE_STEP_DEG = 1e-3
_FOCAL_STEP = 1e-5
_K1_STEP = 1e-5


def mount_geometry(image_size: tuple[int, int], K: F64, pose: GroundPose) -> CameraGeometry:
    """A distortion-free rigid-ground geometry on undistorted pixels (A0 = 0, no ROI)."""
    return CameraGeometry(image_size, K, "none", np.zeros(0), pose.image_to_ground(K),
                          np.zeros(2), pose, sigma_px=0.0)


def _vertical_heights(
    foot_px: F64, head_px: F64, K: F64, mount: F64
) -> F64:
    """(N,) heights of undistorted foot/head pixels for a mount (h, pitch, roll); NaN where
    HE-Net's ``vertical`` method would give no height."""
    pose = GroundPose.from_mount(float(mount[0]), float(mount[1]), float(mount[2]))
    K_inv = np.linalg.inv(K)
    r_foot = foot_px @ K_inv[:, :2].T + K_inv[:, 2]
    r_head = head_px @ K_inv[:, :2].T + K_inv[:, 2]
    height, _, s_head = vertical_heights(r_foot, r_head, pose.up, pose.height_m)
    ok = (r_foot @ pose.up < 0.0) & (s_head > 0.0) & (height >= 0.0)
    return np.where(ok, height, np.nan)


def _lens(model: DistortionModel, coefficients: npt.ArrayLike | None
          ) -> tuple[DistortionModel, F64]:
    c = np.zeros(0) if coefficients is None else np.asarray(coefficients, dtype=np.float64)
    if model == "none" or c.size == 0:
        return "plumb_bob", np.zeros(5)
    if model != "plumb_bob":
        raise ValueError(f"a fitted k1 or focal length through a {model!r} lens is not "
                         "supported (plumb_bob or none)")
    return model, c.copy()


def calibration_height_sigma(
    foot_px: npt.ArrayLike,
    head_px: npt.ArrayLike,
    K: F64,
    mount: tuple[float, float, float],
    covariance: npt.ArrayLike,
    *,
    parameters: tuple[str, ...] | None = None,
    distortion_model: DistortionModel = "none",
    distortion: npt.ArrayLike | None = None,
) -> F64:
    """(N,) 1-σ in metres of the heights of N objects from the calibration's covariance.

    foot_px, head_px: (N, 2) undistorted pixels; K (3, 3); mount: (height_m, pitch_deg,
    roll_deg); covariance (P, P) of ``parameters`` (default: the mount and, for P = 4, the
    focal length, K[0, 0] = K[1, 1]); with ``k1`` among them, the lens (``distortion_model``
    plumb_bob or none, its ``distortion`` coefficients) the pixels were undistorted with.
    All N objects in a few vectorised passes. NaN where the object cannot be measured.
    """
    foot = np.asarray(foot_px, dtype=np.float64).reshape(-1, 2)
    head = np.asarray(head_px, dtype=np.float64).reshape(-1, 2)
    cov = np.asarray(covariance, dtype=np.float64)
    p = cov.shape[0] if cov.ndim == 2 else 0
    names = MOUNT_PARAMETERS[:p] if parameters is None else tuple(parameters)
    if parameters is None and p not in (3, 4):
        raise ValueError(f"covariance must be 3x3 or 4x4 (h, pitch, roll[, f]), got {cov.shape}")
    fitted = FittedCalibration(names, cov)
    x = np.array(mount, dtype=np.float64)
    n = len(foot)
    base = _vertical_heights(foot, head, K, x)
    jac = np.zeros((n, p))
    jac[:, 0] = base / x[0]
    for i in (1, 2):
        step = np.zeros(3)
        step[i] = _ANGLE_STEP_DEG
        up = _vertical_heights(foot, head, K, x + step)
        down = _vertical_heights(foot, head, K, x - step)
        jac[:, i] = (up - down) / (2 * _ANGLE_STEP_DEG)
    i_f, i_k = fitted.index("focal_px"), fitted.index("k1")
    if i_f is not None or i_k is not None:
        # The raw pixels the objects were seen at, once; the lens and focal length then move
        # their undistorted positions (identity for a lens without distortion).
        model, coeffs = _lens(distortion_model, distortion)
        both = np.concatenate([foot, head])
        raw = distort_points(both, K, model, coeffs) if coeffs.any() else both

        def heights(K_: F64, c: F64) -> F64:
            u = undistort_points(raw, K_, "plumb_bob", c) if c.any() else raw
            return _vertical_heights(u[:n], u[n:], K_, x)

        if i_f is not None:
            df = _FOCAL_STEP * K[0, 0]
            bigger, smaller = K.copy(), K.copy()
            bigger[0, 0] = bigger[1, 1] = K[0, 0] + df
            smaller[0, 0] = smaller[1, 1] = K[0, 0] - df
            jac[:, i_f] = (heights(bigger, coeffs) - heights(smaller, coeffs)) / (2 * df)
        if i_k is not None:
            more, less = coeffs.copy(), coeffs.copy()
            more[0] += _K1_STEP
            less[0] -= _K1_STEP
            jac[:, i_k] = (heights(K, more) - heights(K, less)) / (2 * _K1_STEP)
    variance = np.einsum("ni,ij,nj->n", jac, cov, jac)
    return np.asarray(np.sqrt(np.maximum(variance, 0.0)), dtype=np.float64)


def model_height_sigma(
    height_m: npt.ArrayLike, foot_px: npt.ArrayLike, distance_m: npt.ArrayLike,
    focal_px: float, calibration: FittedCalibration,
) -> F64:
    """(N,) the model-error part, metres, of N heights: the calibration's floor, growing
    outside the region it covered (`app.geometry.calibrated`); feet (N, 2) undistorted."""
    h = np.abs(np.asarray(height_m, dtype=np.float64).reshape(-1))
    m = calibration.model_sigma_rel
    if calibration.coverage is None:
        return np.asarray(h * m, dtype=np.float64)
    e = calibration.coverage.extrapolation(np.asarray(foot_px, dtype=np.float64),
                                           np.asarray(distance_m, dtype=np.float64), focal_px)
    return np.asarray(h * np.hypot(m, EXTRAPOLATION_REL * e), dtype=np.float64)


def fitted_height_sigma(
    foot_px: F64, head_px: F64, height_m: F64, distance_m: F64, geometry: CameraGeometry,
) -> F64:
    """(N,) the whole calibration σ, metres, of N heights measured with ``geometry`` (zeros
    without a fitted calibration): the covariance part and the model part in squares.
    foot_px, head_px (N, 2) undistorted; height_m, distance_m (N,) as measured."""
    fitted = geometry.calibration
    pose = geometry.pose
    n = len(foot_px)
    out = np.zeros(n)
    if fitted is None or pose is None or n == 0:
        return out
    ok = (np.isfinite(height_m) & np.isfinite(foot_px).all(axis=1)
          & np.isfinite(head_px).all(axis=1))
    if not ok.any():
        return out
    cov_part = calibration_height_sigma(
        foot_px[ok], head_px[ok], geometry.K, (pose.height_m, pose.pitch_deg, pose.roll_deg),
        fitted.covariance, parameters=fitted.parameters,
        distortion_model=geometry.distortion_model, distortion=geometry.distortion)
    model_part = model_height_sigma(height_m[ok], foot_px[ok], distance_m[ok],
                                    float(geometry.K[0, 0]), fitted)
    out[ok] = np.hypot(cov_part, model_part)
    return out

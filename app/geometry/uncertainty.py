"""How a camera's calibration uncertainty carries into the heights measured with it.

A fitted mount comes with the covariance Σ (P, P) of its parameters, in the order of
``MOUNT_PARAMETERS`` (height m, pitch and roll degrees, and the focal length px when it was
fitted). A height measured with that camera (method ``vertical``) moves with them; to first
order its variance is J Σ Jᵀ, where J (N, P) holds each height's derivatives: exactly
height / camera height for the camera height (heights scale with it), central differences
for the angles and the focal length. This is the calibration part of a height's σ; the
pixel part (HE-Net's ``height_sigma_m``) is independent of it, so the two add in squares.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from app.core.types import F64
from app.geometry.camera import CameraGeometry
from app.geometry.pose import GroundPose
from app.geometry.vertical import vertical_heights

MOUNT_PARAMETERS: tuple[str, ...] = ("height_m", "pitch_deg", "roll_deg", "focal_px")
# Central-difference steps: degrees for the angles, a share of f for the focal length.
_ANGLE_STEP_DEG = 1e-3
_FOCAL_STEP = 1e-5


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


def calibration_height_sigma(
    foot_px: npt.ArrayLike,
    head_px: npt.ArrayLike,
    K: F64,
    mount: tuple[float, float, float],
    covariance: npt.ArrayLike,
) -> F64:
    """(N,) 1-σ in metres of the heights of N objects from the mount's covariance.

    foot_px, head_px: (N, 2) undistorted pixels; K (3, 3); mount: (height_m, pitch_deg,
    roll_deg); covariance (P, P) with P = 3, or 4 when the focal length (K[0, 0] = K[1, 1])
    was fitted too. NaN where the object cannot be measured.
    """
    foot = np.asarray(foot_px, dtype=np.float64).reshape(-1, 2)
    head = np.asarray(head_px, dtype=np.float64).reshape(-1, 2)
    cov = np.asarray(covariance, dtype=np.float64)
    p = cov.shape[0]
    if cov.shape != (p, p) or p not in (3, 4):
        raise ValueError(f"covariance must be 3x3 or 4x4 (h, pitch, roll[, f]), got {cov.shape}")
    x = np.array(mount, dtype=np.float64)
    base = _vertical_heights(foot, head, K, x)
    jac = np.empty((len(foot), p))
    jac[:, 0] = base / x[0]
    for i in (1, 2):
        step = np.zeros(3)
        step[i] = _ANGLE_STEP_DEG
        up = _vertical_heights(foot, head, K, x + step)
        down = _vertical_heights(foot, head, K, x - step)
        jac[:, i] = (up - down) / (2 * _ANGLE_STEP_DEG)
    if p == 4:
        df = _FOCAL_STEP * K[0, 0]
        bigger, smaller = K.copy(), K.copy()
        bigger[0, 0] = bigger[1, 1] = K[0, 0] + df
        smaller[0, 0] = smaller[1, 1] = K[0, 0] - df
        jac[:, 3] = (_vertical_heights(foot, head, bigger, x)
                     - _vertical_heights(foot, head, smaller, x)) / (2 * df)
    variance = np.einsum("ni,ij,nj->n", jac, cov, jac)
    return np.asarray(np.sqrt(np.maximum(variance, 0.0)), dtype=np.float64)

"""Ground markers from a CSV file (u, v, x, z) and the text report of their two fits."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from app.calibration.errors import CalibrationError
from app.core.types import F64
from app.geometry.camera import DistortionModel, apply_homography, undistort_points
from app.geometry.fitting import MarkerFit, ground_to_world_homography

COLUMNS = ("u", "v", "x", "z")


def read_marker_csv(path: str | Path) -> tuple[F64, F64]:
    """Pixels (N, 2) in the original image and ground positions (N, 2) in metres.

    The file has a header naming the columns u, v, x, z (any order, extra columns
    ignored) or no header and those four columns first.
    """
    p = Path(path)
    rows = [r for r in csv.reader(p.read_text(encoding="utf-8").splitlines()) if any(r)]
    if not rows:
        raise CalibrationError(f"{p}: no markers")
    header = [c.strip().lower() for c in rows[0]]
    if set(COLUMNS) <= set(header):
        index = [header.index(c) for c in COLUMNS]
        rows = rows[1:]
    else:
        index = [0, 1, 2, 3]
    try:
        table = np.array([[float(r[i]) for i in index] for r in rows], dtype=np.float64)
    except (ValueError, IndexError) as exc:
        raise CalibrationError(f"{p}: every row needs numbers for u, v, x, z ({exc})") from exc
    table = table.reshape(-1, 4)
    return table[:, :2], table[:, 2:]


def format_marker_report(fit: MarkerFit, pixels_px: F64, ground_xz_m: F64) -> str:
    """A table of both fits: inlier flag and residuals on the ground (m) and image (px)."""
    h, p = fit.homography, fit.pose
    lines = [
        f"homography: {int(h.inliers.sum())}/{len(h.inliers)} inliers; "
        f"pose (PnP): {int(p.inliers.sum())}/{len(p.inliers)} inliers, camera "
        f"{p.ground.height_m:.3f} m above the ground, pitch {p.ground.pitch_deg:.2f}°, "
        f"roll {p.ground.roll_deg:.2f}°",
        f"{'#':>3} {'u':>8} {'v':>8} {'x':>7} {'z':>7} | {'H in':>4} {'H m':>7} {'H px':>7} | "
        f"{'P in':>4} {'P m':>7} {'P px':>7}",
    ]
    for i in range(len(pixels_px)):
        lines.append(
            f"{i:>3} {pixels_px[i, 0]:8.1f} {pixels_px[i, 1]:8.1f} {ground_xz_m[i, 0]:7.3f} "
            f"{ground_xz_m[i, 1]:7.3f} | {'yes' if h.inliers[i] else 'no':>4} "
            f"{h.ground_residual_m[i]:7.3f} {h.image_residual_px[i]:7.2f} | "
            f"{'yes' if p.inliers[i] else 'no':>4} {p.ground_residual_m[i]:7.3f} "
            f"{p.image_residual_px[i]:7.2f}"
        )
    for name, part in (("homography", h), ("pose", p)):
        inl = part.inliers
        if inl.any():
            rms_m = np.sqrt(np.mean(part.ground_residual_m[inl] ** 2))
            rms_px = np.sqrt(np.mean(part.image_residual_px[inl] ** 2))
            lines.append(f"{name} RMS over inliers: {rms_m:.3f} m, {rms_px:.2f} px")
    return "\n".join(lines)


# A markers fit is poor below this share of inliers, in either of its two fits.
MIN_INLIER_SHARE = 0.6


def marker_fit_problems(
    fit: MarkerFit,
    pixels_px: F64,
    K: F64,
    distortion_model: DistortionModel,
    distortion: F64,
    *,
    threshold_m: float,
) -> list[str]:
    """Why a markers fit should not be trusted (empty when it looks sound).

    Poor: fewer than 60 % of the markers inliers of the homography or of the pose; or the
    two fits placing a marker's pixel on the ground more than ``threshold_m`` apart (a
    free homography that no rigid camera over flat ground can produce: a slope, a bad
    marker that RANSAC kept, or distortion the intrinsics do not describe).
    """
    problems = []
    n = len(pixels_px)
    for name, inliers in (("homography", fit.homography.inliers), ("pose (PnP)", fit.pose.inliers)):
        share = float(inliers.mean()) if n else 0.0
        if share < MIN_INLIER_SHARE:
            problems.append(
                f"only {int(inliers.sum())} of {n} markers ({100 * share:.0f} %) are inliers "
                f"of the {name}; at least {100 * MIN_INLIER_SHARE:.0f} % should be"
            )
    undistorted = undistort_points(np.asarray(pixels_px, dtype=np.float64), K,
                                   distortion_model, distortion)
    by_h = apply_homography(fit.homography.homography, undistorted)
    by_pose = apply_homography(
        ground_to_world_homography(fit.pose.rotation, fit.pose.translation, K), undistorted)
    gap = np.linalg.norm(by_h[:, :2] / by_h[:, 2:] - by_pose[:, :2] / by_pose[:, 2:], axis=1)
    worst = int(np.argmax(gap)) if n else 0
    if n and gap[worst] > threshold_m:
        problems.append(
            f"the homography and the PnP pose disagree by up to {gap[worst]:.3f} m on the "
            f"ground (marker #{worst}), over the {threshold_m} m threshold"
        )
    return problems


def marker_pose_covariance(
    fit: MarkerFit,
    pixels_px: F64,
    ground_xz_m: F64,
    K: F64,
    distortion_model: DistortionModel,
    distortion: F64,
) -> F64:
    """(3, 3) covariance of the PnP pose's (height m, pitch °, roll °) over the ground.

    From the Jacobian of the inlier markers' reprojection (undistorted px) in the pose's
    six parameters (Rodrigues vector, translation), scaled by the residuals' variance, then
    carried to the mount's three by central differences.
    """
    import cv2

    from app.geometry.pose import GroundPose

    inl = fit.pose.inliers
    if int(inl.sum()) < 4:
        raise CalibrationError("markers: fewer than 4 pose inliers, no covariance")
    undistorted = undistort_points(np.asarray(pixels_px, dtype=np.float64)[inl], K,
                                   distortion_model, distortion)
    xz = np.asarray(ground_xz_m, dtype=np.float64)[inl]
    world = np.column_stack([xz[:, 0], np.zeros(len(xz)), xz[:, 1]])
    rvec = cv2.Rodrigues(fit.pose.rotation)[0].reshape(3)
    tvec = fit.pose.translation.reshape(3)
    projected, jac = cv2.projectPoints(world, rvec, tvec, K, None)
    residual = projected.reshape(-1, 2) - undistorted
    J = np.asarray(jac, dtype=np.float64)[:, :6]
    dof = max(2 * len(xz) - 6, 1)
    # A noise floor of 0.5 px: exact synthetic markers must not claim a perfect camera.
    variance = max(float((residual**2).sum()) / dof, 0.25)
    cov6 = np.linalg.pinv(J.T @ J) * variance

    def mount(x: F64) -> F64:
        R = np.asarray(cv2.Rodrigues(x[:3])[0], dtype=np.float64)
        pose = GroundPose.from_rotation_translation(R, x[3:])
        return np.array([pose.height_m, pose.pitch_deg, pose.roll_deg])

    x0 = np.concatenate([rvec, tvec])
    G = np.empty((3, 6))
    for i in range(6):
        step = np.zeros(6)
        step[i] = 1e-6
        G[:, i] = (mount(x0 + step) - mount(x0 - step)) / 2e-6
    cov: F64 = G @ cov6 @ G.T
    return 0.5 * (cov + cov.T)

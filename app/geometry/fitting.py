"""Ground fits from marker correspondences: the paper's free homography and a rigid pose.

Markers are points on the ground whose pixel (u, v) in the original image and ground
position (x right, z forward, metres, any origin) are known. Two fits are made:

* `fit_homography_ransac`: OpenCV's RANSAC on Hartley-normalised points, the consensus
  threshold in metres on the ground — the paper's H (image -> ground, undistorted pixels).
* the pose: the camera's rotation and translation with the intrinsics known
  (cv2.solvePnPRansac on the undistorted markers for the inliers, then IPPE and
  Levenberg-Marquardt on them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from app.core.types import F64, Mask
from app.geometry.camera import DistortionModel, apply_homography, distort_points, undistort_points
from app.geometry.pose import GroundPose

MIN_MARKERS = 4
# Smallest/largest singular value of a centred point set below which it counts as a line.
_COLLINEAR_RATIO = 1e-3


def check_marker_layout(points: F64, name: str) -> None:
    """Refuse fewer than 4 points, non-finite values or a (near) collinear layout.

    points: (N, 2). ``name`` names the array in the error message.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if len(pts) < MIN_MARKERS:
        raise ValueError(f"{name}: need at least {MIN_MARKERS} markers, got {len(pts)}")
    if not np.all(np.isfinite(pts)):
        raise ValueError(f"{name}: marker coordinates must be finite")
    if _is_collinear(pts):
        raise ValueError(f"{name}: the {len(pts)} markers lie on a line; spread them over an area")


def _is_collinear(pts: F64) -> bool:
    centred = pts - pts.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    return bool(sv[0] == 0.0 or sv[1] / sv[0] < _COLLINEAR_RATIO)


def hartley_normalisation(points: F64) -> tuple[F64, F64]:
    """Similarity T moving the centroid to 0 and the mean distance from it to √2.

    points: (N, 2). Returns (T (3, 3), normalised points (N, 2)).
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    centroid = pts.mean(axis=0)
    mean_dist = float(np.mean(np.linalg.norm(pts - centroid, axis=1)))
    scale = math.sqrt(2.0) / mean_dist if mean_dist > 0 else 1.0
    T = np.array(
        [[scale, 0.0, -scale * centroid[0]], [0.0, scale, -scale * centroid[1]], [0.0, 0.0, 1.0]]
    )
    return T, (pts - centroid) * scale


def homography_transfer_error(H: F64, src: F64, dst: F64) -> F64:
    """Distance (N,) between H·src and dst, in dst units; inf where H sends src to infinity."""
    mapped = apply_homography(H, src)
    w = mapped[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = mapped[:, :2] / w[:, None]
        err = np.linalg.norm(xy - dst, axis=1)
    return np.where(np.abs(w) > 1e-15, err, np.inf)


@dataclass(frozen=True, eq=False)
class HomographyFit:
    """homography: (3, 3) undistorted pixels -> ground metres.
    inliers: (N,) bool. ground_residual_m: (N,) |H·p − (x, z)|.
    image_residual_px: (N,) distance in the original image between the marker's pixel and
    its ground position mapped back through H⁻¹ and the lens model.
    """

    homography: F64
    inliers: Mask
    ground_residual_m: F64
    image_residual_px: F64


def fit_homography_ransac(
    pixels_px: F64,
    ground_xz_m: F64,
    *,
    threshold_m: float = 0.1,
    max_iterations: int = 2000,
    confidence: float = 0.999,
) -> F64 | None:
    """The homography pixels -> ground by OpenCV's RANSAC (refined by Levenberg-Marquardt
    on the inliers), consensus by the distance on the ground in metres.

    Both point sets are Hartley-normalised first, and the threshold scaled with the ground
    points, so it keeps its meaning in metres. pixels_px: (N, 2) undistorted pixels;
    ground_xz_m: (N, 2). Returns H (3, 3) of unit Frobenius norm, or None when fewer than
    4 markers agree or the agreeing ones lie on a line.
    """
    src = np.asarray(pixels_px, dtype=np.float64).reshape(-1, 2)
    dst = np.asarray(ground_xz_m, dtype=np.float64).reshape(-1, 2)
    T_src, s = hartley_normalisation(src)
    T_dst, d = hartley_normalisation(dst)
    Hn, mask = cv2.findHomography(
        s, d, cv2.RANSAC, threshold_m * float(T_dst[0, 0]), maxIters=max_iterations,
        confidence=confidence,
    )
    if Hn is None or mask is None:
        return None
    inliers = np.asarray(mask, dtype=bool).reshape(-1)
    if inliers.sum() < MIN_MARKERS or _is_collinear(src[inliers]):
        return None
    # A least-squares fit on the whole consensus set: on 50 sets of 36 markers with 2 px
    # noise and 20 % outliers, median ground error 6.9 mm against 7.9 mm for RANSAC's own
    # refinement (the hand-written DLT + RANSAC it replaces: 6.6 mm, 40 times slower).
    Hn, _ = cv2.findHomography(s[inliers], d[inliers], 0)
    H: F64 = np.linalg.inv(T_dst) @ np.asarray(Hn, dtype=np.float64) @ T_src
    return H / np.linalg.norm(H)


@dataclass(frozen=True, eq=False)
class PoseFit:
    """rotation: (3, 3), translation: (3,) with X_c = R X_w + t, the world frame having the
    ground at y_w = 0 (x right, y down, z forward). inliers: (N,) bool.
    ground_residual_m: (N,) distance on the ground between the marker and where its pixel's
    ray meets the fitted ground. image_residual_px: (N,) reprojection error, original image.
    """

    rotation: F64
    translation: F64
    inliers: Mask
    ground_residual_m: F64
    image_residual_px: F64

    @property
    def ground(self) -> GroundPose:
        """The ground plane this pose puts under the camera."""
        return GroundPose.from_rotation_translation(self.rotation, self.translation)

    @property
    def camera_xz_m(self) -> F64:
        """(2,) the camera centre's (x, z) in the markers' frame."""
        centre = -self.rotation.T @ self.translation
        return np.array([centre[0], centre[2]])


@dataclass(frozen=True, eq=False)
class MarkerFit:
    """Both fits of one marker set: the paper's free homography and the rigid pose."""

    homography: HomographyFit
    pose: PoseFit


def fit_markers(
    pixels_px: F64,
    ground_xz_m: F64,
    K: F64,
    distortion_model: DistortionModel,
    distortion: F64,
    *,
    threshold_m: float = 0.1,
    threshold_px: float = 4.0,
) -> MarkerFit:
    """Fit a homography and a camera pose to ground markers.

    pixels_px: (N, 2) in the original (distorted) image; ground_xz_m: (N, 2) metres.
    threshold_m: RANSAC consensus distance on the ground (homography); threshold_px:
    reprojection threshold of the PnP RANSAC. Raises ValueError on fewer than 4 markers,
    a collinear layout or a fit that finds no consensus.
    """
    pix = np.asarray(pixels_px, dtype=np.float64).reshape(-1, 2)
    xz = np.asarray(ground_xz_m, dtype=np.float64).reshape(-1, 2)
    if len(pix) != len(xz):
        raise ValueError(f"markers: {len(pix)} pixel positions but {len(xz)} ground positions")
    check_marker_layout(pix, "markers (u, v)")
    check_marker_layout(xz, "markers (x, z)")
    undist = undistort_points(pix, K, distortion_model, distortion)

    H = fit_homography_ransac(undist, xz, threshold_m=threshold_m)
    if H is None:
        raise ValueError(
            f"markers: no homography agrees with 4 or more markers within {threshold_m} m; "
            "check the marker table or raise the threshold"
        )
    ground_err = homography_transfer_error(H, undist, xz)
    back = apply_homography(_inverse(H), xz)
    back_px = distort_points(back[:, :2] / back[:, 2:], K, distortion_model, distortion)
    h_fit = HomographyFit(
        homography=H,
        inliers=ground_err < threshold_m,
        ground_residual_m=ground_err,
        image_residual_px=np.linalg.norm(back_px - pix, axis=1),
    )
    pose = _fit_pose(undist, pix, xz, K, distortion_model, distortion, threshold_px)
    return MarkerFit(homography=h_fit, pose=pose)


def _fit_pose(
    undist: F64,
    pix: F64,
    xz: F64,
    K: F64,
    distortion_model: DistortionModel,
    distortion: F64,
    threshold_px: float,
) -> PoseFit:
    world = np.column_stack([xz[:, 0], np.zeros(len(xz)), xz[:, 1]])
    # The markers are coplanar. RANSAC's default minimal solver (EPnP) and the refit OpenCV
    # runs after AP3P both break down on a plane, so RANSAC (AP3P) picks the inliers only;
    # the pose is then solved on them with IPPE (made for planes) and polished by LM.
    ok, _, _, idx = cv2.solvePnPRansac(
        world, undist, K, None, reprojectionError=threshold_px, iterationsCount=500,
        confidence=0.999, flags=cv2.SOLVEPNP_AP3P,
    )
    if not ok or idx is None or len(idx) < MIN_MARKERS:
        raise ValueError(
            f"markers: no camera pose agrees with 4 or more markers within {threshold_px} px"
        )
    inl = np.zeros(len(xz), dtype=bool)
    inl[np.asarray(idx, dtype=np.intp).reshape(-1)] = True
    _, rvec, tvec = cv2.solvePnP(world[inl], undist[inl], K, None, flags=cv2.SOLVEPNP_IPPE)
    rvec, tvec = cv2.solvePnPRefineLM(world[inl], undist[inl], K, None, rvec, tvec)
    R = np.asarray(cv2.Rodrigues(rvec)[0], dtype=np.float64)
    t = np.asarray(tvec, dtype=np.float64).reshape(3)
    if -(R @ np.array([0.0, -1.0, 0.0])) @ t <= 0.0:
        raise ValueError(
            "markers: the fitted camera lies below the ground; are the axes mirrored? "
            "x must point right when looking along z"
        )
    proj = apply_homography(_inverse(ground_to_world_homography(R, t, K)), xz)
    proj_px = distort_points(proj[:, :2] / proj[:, 2:], K, distortion_model, distortion)
    image_err = np.linalg.norm(proj_px - pix, axis=1)
    ground_err = homography_transfer_error(ground_to_world_homography(R, t, K), undist, xz)
    return PoseFit(R, t, image_err < threshold_px, ground_err, image_err)


def ground_to_world_homography(R: F64, t: F64, K: F64) -> F64:
    """Undistorted pixels -> the world ground frame (x, z) implied by the pose X_c = R X_w + t."""
    world_to_image = K @ np.column_stack([R[:, 0], R[:, 2], t])
    H = _inverse(world_to_image)
    return H / np.linalg.norm(H)


def _inverse(H: F64) -> F64:
    inv: F64 = np.linalg.inv(np.asarray(H, dtype=np.float64))
    return inv

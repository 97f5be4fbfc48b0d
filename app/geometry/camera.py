"""The compiled camera: intrinsics, lens distortion, ground and ROI as numpy arrays.

`CameraGeometry` is what HE-Net runs on. It is built from a `CameraProfile`
(``profile.geometry()``) and never touches files. Pixel coordinates follow OpenCV:
u to the right, v down, the centre of the top-left pixel at (0, 0). Camera coordinates:
x right, y down, z forward (metres).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np

from app.core.types import F64
from app.geometry.calibrated import FittedCalibration
from app.geometry.polygon import PolygonEdges
from app.geometry.pose import GroundPose

DistortionModel = Literal["none", "plumb_bob", "fisheye"]
Method = Literal["mohe", "vertical"]

# cv2.undistortPoints runs a fixed 5 iterations by default, which leaves errors of a
# pixel or more towards the corners of strongly distorted lenses; iterate to convergence.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


def undistort_points(points_px: F64, K: F64, model: DistortionModel, coefficients: F64) -> F64:
    """Remove lens distortion from pixel positions, all points in one OpenCV call.

    points_px: (N, 2) pixels of the original (distorted) image.
    Returns (N, 2) pixels of the ideal pinhole camera with the same K.
    """
    if model == "none":
        return np.array(points_px, dtype=np.float64).reshape(-1, 2)
    pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 1, 2)
    if pts.shape[0] == 0:
        return pts.reshape(0, 2)
    if model == "fisheye":
        out = cv2.fisheye.undistortPoints(
            pts, K, coefficients, P=K, criteria=_UNDISTORT_CRITERIA
        )
    else:
        out = cv2.undistortPoints(pts, K, coefficients, P=K, criteria=_UNDISTORT_CRITERIA)
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


def distort_points(points_px: F64, K: F64, model: DistortionModel, coefficients: F64) -> F64:
    """Inverse of `undistort_points`: ideal pinhole pixels (N, 2) -> original pixels (N, 2)."""
    pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    if pts.shape[0] == 0 or model == "none":
        return pts.copy()
    rays = np.column_stack([pts, np.ones(len(pts))]) @ np.linalg.inv(K).T
    zero = np.zeros(3)
    if model == "fisheye":
        out, _ = cv2.fisheye.projectPoints(rays.reshape(-1, 1, 3), zero, zero, K, coefficients)
    else:
        out, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), zero, zero, K, coefficients)
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


def apply_homography(H: F64, points: F64) -> F64:
    """Map (N, 2) points through a 3x3 homography; returns (N, 3) homogeneous (x, y, w)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    return np.column_stack([pts, np.ones(len(pts))]) @ H.T


def _affine_scale(sx: float, sy: float) -> F64:
    """Pixel map of a resize by (sx, sy) with pixel centres kept (as cv2.resize does)."""
    return np.array(
        [[sx, 0.0, 0.5 * (sx - 1.0)], [0.0, sy, 0.5 * (sy - 1.0)], [0.0, 0.0, 1.0]]
    )


@dataclass(frozen=True, eq=False)
class CameraGeometry:
    """One camera, compiled for HE-Net.

    image_size: (width, height) px of the frames the boxes come from.
    K: (3, 3) intrinsic matrix, pixels.
    distortion_model / distortion: lens model and its coefficients ((5,) plumb_bob
        k1 k2 p1 p2 k3, (4,) fisheye k1..k4, (0,) none).
    homography: (3, 3) image -> ground, applied to *undistorted* pixels; its output
        (x, y_fwd) plus ``camera_position`` gives the ground position relative to the
        camera in metres (the paper's z = y_fwd / w + A0[1]).
    camera_position: (2,) the paper's A0, metres.
    pose: the rigid camera pose over a flat ground, or None for a free homography.
    roi: (M, 2) polygon in undistorted pixels, or None for the whole frame.
    sigma_px: image noise on the box points used for ``height_sigma_m``.
    survey_homography: (3, 3) undistorted pixels -> the surveyed ground frame (a markers
        profile's own x, z, as measured on site), or None: ground positions are then
        reported relative to the camera.
    calibration: the fitted calibration's parameters, covariance, model floor and covered
        region (app.geometry.calibrated, app.geometry.uncertainty), or None when not fitted.
    Derived: K_inv; ray_to_ground (3, 3) = ±H·K; roi_edges, the ROI ready for tests.
    """

    image_size: tuple[int, int]
    K: F64
    distortion_model: DistortionModel
    distortion: F64
    homography: F64
    camera_position: F64
    pose: GroundPose | None
    roi: F64 | None = None
    sigma_px: float = 1.0
    survey_homography: F64 | None = None
    calibration: FittedCalibration | None = None
    K_inv: F64 = field(init=False, repr=False)
    ray_to_ground: F64 = field(init=False, repr=False)
    roi_edges: PolygonEdges | None = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "K_inv", np.linalg.inv(self.K))
        # H·K maps a ray K⁻¹(u, v, 1)ᵀ straight to the ground; its sign is chosen so that
        # w > 0 for ground points in front of the camera (H is defined up to scale).
        sign = float(np.sign(apply_homography(self.homography, self._ground_ahead_px())[0, 2]))
        object.__setattr__(self, "ray_to_ground", sign * self.homography @ self.K)
        edges = None if self.roi is None else PolygonEdges.from_vertices(self.roi)
        object.__setattr__(self, "roi_edges", edges)

    def _ground_ahead_px(self) -> F64:
        """(1, 2) undistorted pixel of some ground point in front of the camera.

        The sign of w there is the sign for every point below the homography's horizon.
        With a pose it is a point straight ahead, far enough to be in front even for an
        upward-looking camera; without one it is the bottom centre of the frame, which the
        profile validation guarantees lies on the ground ahead.
        """
        if self.pose is not None:
            up_z, fwd_z = float(self.pose.up[2]), float(self.pose.forward[2])
            ahead = 2.0 * self.pose.height_m * (1.0 + abs(up_z) / fwd_z)
            point = self.pose.ground_to_camera(np.array([[0.0, ahead]]))[0]
            pixel = self.K @ point
            ahead_px: F64 = (pixel[:2] / pixel[2]).reshape(1, 2)
            return ahead_px
        w, h = self.image_size
        return undistort_points(
            np.array([[0.5 * (w - 1), h - 1.0]]), self.K, self.distortion_model, self.distortion
        )

    @property
    def default_method(self) -> Method:
        """``vertical`` where the ground is a rigid pose, ``mohe`` for a free homography."""
        return "vertical" if self.pose is not None else "mohe"

    def undistort(self, points_px: F64) -> F64:
        """(N, 2) original pixels -> (N, 2) undistorted pixels of this camera."""
        return undistort_points(points_px, self.K, self.distortion_model, self.distortion)

    def scaled_to(self, width: int, height: int) -> CameraGeometry:
        """The same camera seen at another resolution with the same aspect ratio.

        K, the homography and the ROI follow the resize; distortion (in normalised
        coordinates) and the pose do not change. Raises ValueError naming both sizes when
        the aspect ratio differs by more than the rounding of one pixel.
        """
        w0, h0 = self.image_size
        if width <= 0 or height <= 0:
            raise ValueError(f"scaled_to: size must be positive, got {width}x{height}")
        sx, sy = width / w0, height / h0
        if round(h0 * sx) != height and round(w0 * sy) != width:
            raise ValueError(
                f"scaled_to: {width}x{height} does not have the aspect ratio of the "
                f"profile's {w0}x{h0}"
            )
        S = _affine_scale(sx, sy)
        calibration = None if self.calibration is None else self.calibration.scaled(sx, sy)
        roi = None
        if self.roi is not None:
            roi = np.column_stack([self.roi, np.ones(len(self.roi))]) @ S[:2].T
        return CameraGeometry(
            image_size=(width, height),
            K=S @ self.K,
            distortion_model=self.distortion_model,
            distortion=self.distortion,
            homography=self.homography @ np.linalg.inv(S),
            camera_position=self.camera_position,
            pose=self.pose,
            roi=roi,
            sigma_px=self.sigma_px,
            survey_homography=(
                None if self.survey_homography is None
                else self.survey_homography @ np.linalg.inv(S)
            ),
            calibration=calibration,
        )

    @property
    def calibration_covariance(self) -> F64 | None:
        """(P, P) covariance of the fitted calibration's parameters, or None."""
        return None if self.calibration is None else self.calibration.covariance

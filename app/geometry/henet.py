"""HE-Net: boxes in pixels -> object heights in metres, all boxes in one matrix expression.

Two methods, both on the *undistorted* foot (bottom middle) and head (top middle) points:

``mohe`` — the paper (Wei, Jiang, Yilmaz 2021) exactly::

    (x, y_fwd, w)ᵀ = H · (u_f, v_f, 1)ᵀ          ground position of the foot
    z = y_fwd / w + A0[1]                        its depth
    P = z · K⁻¹ · (u, v, 1)ᵀ                     foot and head back-projected at that depth
    height = P_foot.y − P_head.y                 (camera y points down)

``vertical`` — exact for any pitch and roll when the camera's pose over the ground is
known: the foot ray meets the ground plane ``up · X = −h`` at X_f; the height is the
distance along ``up`` from X_f to the point of the vertical line X_f + λ·up closest to
the head ray. For a level camera both agree (to 1e-9 in the tests); under pitch ``mohe``
takes the forward ground distance for the depth and measures along the tilted image axis,
so it parts from ``vertical``. Measured (tests/geometry/test_henet.py) for a camera 1.5 m
up, f = 1000 px, a 1.75 m person straight ahead at 5 / 10 / 20 / 40 m, mohe's error is
−1.4 / −0.3 / +0.2 / +0.5 % at 5° pitch, −1.2 / +0.9 / +2.0 / +2.5 % at 10° and
+0.6 / +3.7 / +5.4 / +6.3 % at 15°; vertical is exact.

``ground_xz_m``: for a mount or plane ground, x right and z forward on the ground from the
point below the camera; for a free homography, H's output plus A0 (the paper's frame); for
ground markers, the markers' own frame, as surveyed (the foot through their homography).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import cast

import numpy as np
import numpy.typing as npt

from app.core.choices import METHODS, MethodChoice
from app.core.types import F64, Mask
from app.geometry.camera import CameraGeometry, Method, apply_homography
from app.geometry.uncertainty import fitted_height_sigma
from app.geometry.vertical import vertical_heights

# Why a height is null, in order of precedence (the first that applies is reported).
REASONS: tuple[str, ...] = (
    "invalid_box",
    "foot_above_horizon",
    "behind_camera",
    "head_behind_camera",
    "outside_roi",
    "negative_height",
    "not_measurable",
)
_REASON_TABLE = np.array((None, *REASONS), dtype=object)
_CODE = {name: i + 1 for i, name in enumerate(REASONS)}
# Finite-difference step for height_sigma_m, pixels (heights are smooth at this scale), and
# the offsets of the base point and its ±u, ±v copies.
_FD_STEP_PX = 0.05
_FD_OFFSETS = _FD_STEP_PX * np.array([[0.0, 0.0], [1, 0], [-1, 0], [0, 1], [0, -1]])


@dataclass(frozen=True, eq=False)
class HeightEstimates:
    """Per-box results, all arrays of length N.

    foot_px, head_px: (N, 2) undistorted pixels of the bottom-middle and top-middle points.
    in_roi: (N,) bool, the undistorted foot inside the profile's ROI.
    distance_m: (N,) depth of the foot along the optical axis (NaN where the foot is not on
        the ground ahead).
    ground_xz_m: (N, 2) the foot on the ground, x right and z forward, metres.
    height_m: (N,) float64, NaN where not measurable; never negative or infinite.
    height_sigma_m: (N,) standard deviation of height_m: the pixel and calibration parts
        added in squares.
    reason: why height_m is NaN (one of REASONS), None where it is valid.
    method: "mohe" or "vertical", the method actually used.
    height_sigma_pixel_m: (N,) the part from sigma_px of image noise on foot and head.
    height_sigma_calibration_m: (N,) the part from the camera's fitted covariance
        (`CameraGeometry.calibration`: its covariance, model floor and covered region,
        `app.geometry.uncertainty`); 0 for a camera without one.
    """

    foot_px: F64
    head_px: F64
    in_roi: npt.NDArray[np.bool_]
    distance_m: F64
    ground_xz_m: F64
    height_m: F64
    height_sigma_m: F64
    reason: tuple[str | None, ...]
    method: Method
    height_sigma_pixel_m: F64
    height_sigma_calibration_m: F64

    def __len__(self) -> int:
        return int(self.height_m.shape[0])


def _box_points(boxes_xyxy: npt.ArrayLike) -> F64:
    """(2N, 2): the N feet ((x1 + x2) / 2, y2), then the N heads ((x1 + x2) / 2, y1)."""
    boxes = np.asarray(boxes_xyxy, dtype=np.float64)
    if boxes.size == 0:
        boxes = boxes.reshape(0, 4)
    if boxes.ndim != 2 or boxes.shape[1] != 4:
        raise ValueError(f"boxes_xyxy must have shape (N, 4), got {boxes.shape}")
    n = len(boxes)
    points = np.empty((2 * n, 2))
    points[:n, 0] = points[n:, 0] = 0.5 * (boxes[:, 0] + boxes[:, 2])
    points[:n, 1] = boxes[:, 3]
    points[n:, 1] = boxes[:, 1]
    return points


def estimate_heights(
    boxes_xyxy: npt.ArrayLike,
    geometry: CameraGeometry,
    *,
    method: MethodChoice = "auto",
    sigma_px: float | None = None,
) -> HeightEstimates:
    """Heights of N upright objects from their boxes.

    boxes_xyxy: (N, 4) x1 y1 x2 y2 in pixels of the ORIGINAL (distorted) image.
    method: "auto" takes the geometry's default (vertical for a rigid ground, mohe for a
        free homography); "vertical" needs a rigid ground pose.
    sigma_px: image noise on foot and head (default: the profile's sigma_px); 0 skips it.
    """
    return _estimate(_box_points(boxes_xyxy), geometry, method, sigma_px)


def estimate_heights_from_points(
    foot_px: npt.ArrayLike,
    head_px: npt.ArrayLike,
    geometry: CameraGeometry,
    *,
    method: MethodChoice = "auto",
    sigma_px: float | None = None,
) -> HeightEstimates:
    """As `estimate_heights`, from (N, 2) foot and head points in original pixels."""
    foot = np.asarray(foot_px, dtype=np.float64).reshape(-1, 2)
    head = np.asarray(head_px, dtype=np.float64).reshape(-1, 2)
    if foot.shape != head.shape:
        raise ValueError(f"foot_px {foot.shape} and head_px {head.shape} must have equal shapes")
    return _estimate(np.concatenate([foot, head]), geometry, method, sigma_px)


def _estimate(
    points: F64, geometry: CameraGeometry, method: MethodChoice, sigma_px: float | None
) -> HeightEstimates:
    """points: (2N, 2) original pixels, N feet then N heads (a fresh array, changed here)."""
    used = _resolve_method(geometry, method)
    sigma = geometry.sigma_px if sigma_px is None else float(sigma_px)
    if not (math.isfinite(sigma) and sigma >= 0.0):
        raise ValueError(f"sigma_px must be a finite number >= 0, got {sigma_px}")
    n = len(points) // 2

    finite = cast(Mask, np.isfinite(points).all(axis=1))
    invalid: Mask | None = None
    if not finite.all():
        # Bad boxes get a harmless point now and their reason at the end.
        invalid = ~(finite[:n] & finite[n:])
        points[np.concatenate([invalid, invalid])] = 0.0
    if sigma > 0.0:
        # One undistortion call for the points and their ±step copies: (5·2N, 2).
        points = (points[None] + _FD_OFFSETS[:, None]).reshape(-1, 2)
    undistorted = geometry.undistort(points)
    # Rays K⁻¹ (u, v, 1)ᵀ of every point, one matrix product: (2N or 5·2N, 3), z = 1.
    K_inv = geometry.K_inv
    rays = undistorted @ K_inv[:, :2].T + K_inv[:, 2]
    if sigma > 0.0:
        # Pairs: (foot, head), then (foot ±u/±v, head), then (foot, head ±u/±v).
        r = rays.reshape(5, 2 * n, 3)
        foot0, head0 = r[0, :n], r[0, n:]
        r_foot = np.concatenate([foot0, *r[1:, :n], foot0, foot0, foot0, foot0])
        r_head = np.concatenate([head0, head0, head0, head0, head0, *r[1:, n:]])
    else:
        r_foot, r_head = rays[:n], rays[n:]

    core = _mohe if used == "mohe" else _vertical
    height_all, distance, ground, above, second = core(r_foot, r_head, geometry, n)
    height = height_all[:n]
    if sigma > 0.0:
        pairs = height_all[n:].reshape(4, 2, n)  # (foot u, foot v, head u, head v) × (+, −)
        jac = (pairs[:, 0] - pairs[:, 1]) * (0.5 / _FD_STEP_PX)
        height_sigma = sigma * np.sqrt(np.einsum("kn,kn->n", jac, jac))
    else:
        height_sigma = np.zeros(n)

    foot_u, head_u = undistorted[:n], undistorted[n : 2 * n]
    if geometry.survey_homography is not None:
        # A markers profile reports positions in the markers' own frame, as surveyed.
        mapped = apply_homography(geometry.survey_homography, foot_u)
        with np.errstate(divide="ignore", invalid="ignore"):
            ground = mapped[:, :2] / mapped[:, 2:]
    sigma_calibration = fitted_height_sigma(foot_u, head_u, height, distance, geometry)
    pixel_sigma = height_sigma
    height_sigma = np.hypot(pixel_sigma, sigma_calibration)
    roi = geometry.roi_edges
    in_roi = np.ones(n, dtype=bool) if roi is None else roi.contains(foot_u)
    fine = height >= 0.0  # False for negative and NaN heights
    all_in_roi = roi is None or bool(in_roi.all())
    if invalid is None and all_in_roi and fine.all() and not (above | second).any():
        reason: tuple[str | None, ...] = (None,) * n
    else:
        second_code = _CODE["behind_camera" if used == "mohe" else "head_behind_camera"]
        code = np.where(
            above, _CODE["foot_above_horizon"],
            np.where(second, second_code,
                     np.where(~in_roi, _CODE["outside_roi"],
                              np.where(height < 0.0, _CODE["negative_height"],
                                       np.where(fine, 0, _CODE["not_measurable"])))),
        )
        if invalid is not None:
            code[invalid] = _CODE["invalid_box"]
            in_roi = in_roi & ~invalid
            foot_u = np.where(invalid[:, None], np.nan, foot_u)
            head_u = np.where(invalid[:, None], np.nan, head_u)
        valid = code == 0
        # Where the foot is not on the ground ahead, distance and position mean nothing.
        off_ground = (code > 0) & (code <= _CODE["behind_camera"])
        height = np.where(valid, height, np.nan)
        height_sigma = np.where(valid, height_sigma, np.nan)
        pixel_sigma = np.where(valid, pixel_sigma, np.nan)
        sigma_calibration = np.where(valid, sigma_calibration, np.nan)
        distance = np.where(off_ground, np.nan, distance)
        ground = np.where(off_ground[:, None], np.nan, ground)
        reason = tuple(_REASON_TABLE[code].tolist())
    return HeightEstimates(
        foot_px=foot_u,
        head_px=head_u,
        in_roi=in_roi,
        distance_m=distance,
        ground_xz_m=ground,
        height_m=height,
        height_sigma_m=height_sigma,
        reason=reason,
        method=used,
        height_sigma_pixel_m=pixel_sigma,
        height_sigma_calibration_m=sigma_calibration,
    )


def _resolve_method(geometry: CameraGeometry, method: MethodChoice) -> Method:
    if method == "auto":
        return geometry.default_method
    if method == "vertical" and geometry.pose is None:
        raise ValueError(
            "method 'vertical' needs a rigid ground (mount, plane or markers); this profile "
            "has only a free homography, use 'mohe' or 'auto'"
        )
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    return method


# height (M,), then for the first n pairs: distance (n,), ground_xz (n, 2), foot above the
# horizon (n,), and the method's second failure (behind camera / head behind camera) (n,).
_Core = tuple[F64, F64, F64, Mask, Mask]


def _mohe(r_foot: F64, r_head: F64, geometry: CameraGeometry, n: int) -> _Core:
    """The paper's equations on M foot/head ray pairs (the first n are the boxes)."""
    # (x, y_fwd, w) = H (u, v, 1)ᵀ = H K ray, with the sign making w > 0 ahead of the camera.
    mapped = r_foot @ geometry.ray_to_ground.T
    w = mapped[:, 2]
    above = ~(w > 0.0)  # on or beyond the horizon line of H
    ground = mapped[:, :2] / np.where(above, 1.0, w)[:, None] + geometry.camera_position
    z = ground[:, 1]
    # P = z K⁻¹ (u, v, 1)ᵀ for foot and head; height = P_foot.y − P_head.y.
    height = z * r_foot[:, 1] - z * r_head[:, 1]
    zn = z[:n]
    # Behind the camera: the foot's depth is not positive (checked after `above`).
    return height, zn, ground[:n], above[:n], ~(zn > 0.0)


def _vertical(r_foot: F64, r_head: F64, geometry: CameraGeometry, n: int) -> _Core:
    """Foot on the ground plane, height along the normal to the head ray's closest point."""
    pose = geometry.pose
    assert pose is not None  # _resolve_method only picks vertical with a pose
    height, x_foot, s_head = vertical_heights(r_foot, r_head, pose.up, pose.height_m)
    above = r_foot[:n] @ pose.up >= 0.0
    ground = (x_foot[:n] + pose.height_m * pose.up) @ pose.ground_axes
    # Head behind the camera: the closest point on its ray has s <= 0 (checked after `above`).
    return height, x_foot[:n, 2], ground, above, ~(s_head[:n] > 0.0)

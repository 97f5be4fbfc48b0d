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
the head ray. For a level camera both agree; under pitch ``mohe`` takes the forward
ground distance for the depth and measures along the tilted image axis, so it parts from
``vertical`` (see tests/geometry/test_henet.py for the measured amounts).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from app.geometry.camera import CameraGeometry, Method, apply_homography
from app.geometry.polygon import points_in_polygon

F64 = npt.NDArray[np.float64]
MethodChoice = Literal["auto", "mohe", "vertical"]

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
# Finite-difference step for height_sigma_m, pixels (heights are smooth at this scale).
_FD_STEP_PX = 0.05


@dataclass(frozen=True, eq=False)
class HeightEstimates:
    """Per-box results, all arrays of length N.

    foot_px, head_px: (N, 2) undistorted pixels of the bottom-middle and top-middle points.
    in_roi: (N,) bool, the undistorted foot inside the profile's ROI.
    distance_m: (N,) depth of the foot along the optical axis (NaN where the foot is not on
        the ground ahead).
    ground_xz_m: (N, 2) the foot on the ground, x right and z forward, metres.
    height_m: (N,) float64, NaN where not measurable; never negative or infinite.
    height_sigma_m: (N,) standard deviation of height_m from sigma_px on foot and head.
    reason: why height_m is NaN (one of REASONS), None where it is valid.
    method: "mohe" or "vertical", the method actually used.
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

    def __len__(self) -> int:
        return int(self.height_m.shape[0])


def foot_head_from_boxes(boxes_xyxy: npt.ArrayLike) -> tuple[F64, F64]:
    """Bottom-middle and top-middle points of (N, 4) x1 y1 x2 y2 boxes -> two (N, 2) arrays."""
    boxes = np.asarray(boxes_xyxy, dtype=np.float64)
    if boxes.size == 0:
        boxes = boxes.reshape(0, 4)
    if boxes.ndim != 2 or boxes.shape[1] != 4:
        raise ValueError(f"boxes_xyxy must have shape (N, 4), got {boxes.shape}")
    u = 0.5 * (boxes[:, 0] + boxes[:, 2])
    return np.column_stack([u, boxes[:, 3]]), np.column_stack([u, boxes[:, 1]])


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
    foot, head = foot_head_from_boxes(boxes_xyxy)
    return estimate_heights_from_points(foot, head, geometry, method=method, sigma_px=sigma_px)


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
    used = _resolve_method(geometry, method)
    sigma = geometry.sigma_px if sigma_px is None else float(sigma_px)
    if not (np.isfinite(sigma) and sigma >= 0.0):
        raise ValueError(f"sigma_px must be a finite number >= 0, got {sigma_px}")
    n = len(foot)
    invalid = ~(np.all(np.isfinite(foot), axis=1) & np.all(np.isfinite(head), axis=1))
    foot = np.where(invalid[:, None], 0.0, foot)
    head = np.where(invalid[:, None], 0.0, head)

    # One undistortion call for the points and, when sigma is wanted, their ±step copies.
    steps = _fd_offsets() if sigma > 0.0 else np.zeros((1, 2))
    k = len(steps)
    raw = np.concatenate([(foot[None] + steps[:, None]).reshape(-1, 2),
                          (head[None] + steps[:, None]).reshape(-1, 2)])
    und = geometry.undistort(raw).reshape(2, k, n, 2)
    foot_u, head_u = und[0, 0], und[1, 0]

    if sigma > 0.0:
        # Pairs (foot variant i, head 0) for i = 1..4, then (foot 0, head variant j).
        f_var = np.concatenate([und[0, 1:], np.broadcast_to(und[0, 0], (k - 1, n, 2))])
        h_var = np.concatenate([np.broadcast_to(und[1, 0], (k - 1, n, 2)), und[1, 1:]])
        f_all = np.concatenate([foot_u[None], f_var]).reshape(-1, 2)
        h_all = np.concatenate([head_u[None], h_var]).reshape(-1, 2)
    else:
        f_all, h_all = foot_u, head_u
    core = _mohe if used == "mohe" else _vertical
    height_all, distance_all, ground_all, above_all, behind_all, head_behind_all = core(
        f_all, h_all, geometry
    )
    height = height_all[:n]
    if sigma > 0.0:
        pairs = height_all[n:].reshape(4, 2, n)  # (foot u, foot v, head u, head v) × (+, −)
        jac = (pairs[:, 0] - pairs[:, 1]) / (2.0 * _FD_STEP_PX)
        height_sigma = sigma * np.sqrt(np.sum(jac * jac, axis=0))
    else:
        height_sigma = np.zeros(n)

    in_roi = np.ones(n, dtype=bool) if geometry.roi is None else points_in_polygon(
        foot_u, geometry.roi
    )
    above, behind, head_behind = above_all[:n], behind_all[:n], head_behind_all[:n]
    with np.errstate(invalid="ignore"):
        negative = height < 0.0
    conditions = np.stack(
        [invalid, above, behind, head_behind, ~in_roi, negative, ~np.isfinite(height)]
    )
    code = np.where(conditions.any(axis=0), conditions.argmax(axis=0) + 1, 0)
    valid = code == 0
    off_ground = invalid | above | behind
    distance = np.where(off_ground, np.nan, distance_all[:n])
    ground = np.where(off_ground[:, None], np.nan, ground_all[:n])
    return HeightEstimates(
        foot_px=np.where(invalid[:, None], np.nan, foot_u),
        head_px=np.where(invalid[:, None], np.nan, head_u),
        in_roi=in_roi & ~invalid,
        distance_m=distance,
        ground_xz_m=ground,
        height_m=np.where(valid, height, np.nan),
        height_sigma_m=np.where(valid, height_sigma, np.nan),
        reason=tuple(_REASON_TABLE[code].tolist()),
        method=used,
    )


def _resolve_method(geometry: CameraGeometry, method: MethodChoice) -> Method:
    if method == "auto":
        return geometry.default_method
    if method == "vertical" and geometry.pose is None:
        raise ValueError(
            "method 'vertical' needs a rigid ground (mount, plane or markers); this profile "
            "has only a free homography, use 'mohe' or 'auto'"
        )
    if method not in ("mohe", "vertical"):
        raise ValueError(f"method must be 'auto', 'mohe' or 'vertical', got {method!r}")
    return method


def _fd_offsets() -> F64:
    """Base point then ±step in u and ±step in v: (5, 2)."""
    s = _FD_STEP_PX
    return np.array([[0.0, 0.0], [s, 0.0], [-s, 0.0], [0.0, s], [0.0, -s]])


def _rays(points_px: F64, geometry: CameraGeometry) -> F64:
    """(N, 2) undistorted pixels -> (N, 3) rays K⁻¹ (u, v, 1)ᵀ (z component 1)."""
    return np.column_stack([points_px, np.ones(len(points_px))]) @ geometry.K_inv.T


_Core = tuple[F64, F64, F64, npt.NDArray[np.bool_], npt.NDArray[np.bool_], npt.NDArray[np.bool_]]


def _mohe(foot_u: F64, head_u: F64, geometry: CameraGeometry) -> _Core:
    """The paper's equations on M foot/head pairs: height, depth, ground xz and failures."""
    mapped = apply_homography(geometry.homography, foot_u)
    w = mapped[:, 2]
    # Points on or beyond the horizon line of H map with the other sign of w.
    above = ~(w * geometry.homography_sign > 0.0)
    w_safe = np.where(above, 1.0, w)
    ground = mapped[:, :2] / w_safe[:, None] + geometry.camera_position
    z = ground[:, 1]
    behind = ~above & ~(z > 0.0)
    p_foot = z[:, None] * _rays(foot_u, geometry)
    p_head = z[:, None] * _rays(head_u, geometry)
    height = p_foot[:, 1] - p_head[:, 1]
    no_head = np.zeros(len(z), dtype=bool)
    return height, z, ground, above, behind, no_head


def _vertical(foot_u: F64, head_u: F64, geometry: CameraGeometry) -> _Core:
    """Foot on the ground plane, height along the normal to the head ray's closest point."""
    pose = geometry.pose
    assert pose is not None  # _resolve_method only picks vertical with a pose
    up, h = pose.up, pose.height_m
    r_f, r_h = _rays(foot_u, geometry), _rays(head_u, geometry)
    down = r_f @ up
    above = ~(down < 0.0)
    s_f = -h / np.where(above, -1.0, down)
    x_f = s_f[:, None] * r_f
    # Minimise |s·r_h − (X_f + λ·up)|² over (s, λ); up·X_f = −h on the ground.
    b = r_h @ up
    denom = np.einsum("ij,ij->i", r_h, r_h) - b * b
    s_h = (np.einsum("ij,ij->i", r_h, x_f) + b * h) / np.where(denom > 0.0, denom, np.nan)
    height = b * s_h + h
    head_behind = ~above & ~(s_h > 0.0)
    on_ground = x_f + h * up
    ground = np.column_stack([on_ground @ pose.right, on_ground @ pose.forward])
    behind = np.zeros(len(s_f), dtype=bool)
    return height, x_f[:, 2], ground, above, behind, head_behind

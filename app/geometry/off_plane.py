"""How far a height moves when the ground under the foot is not the camera's plane.

Every height stands its foot on the camera's ground plane: the foot pixel's ray meets the
plane at depth z, and the height scales with that depth. Where the real ground lies δ above
the plane there (a street rising away, a kerb, a ramp), the foot is where the ray is δ
above the plane, at depth z·(1 − δ/D), D being the camera's drop to the plane at the foot;
the height scales the same way, so to first order

    ∂h/∂δ = −h / D,   σ_h = |h| · σ_δ(z) / D.

The ground's offset is unknown, and the farther ahead the more it can be: σ_δ grows in
proportion with the distance, ``ground_sigma_m`` at GROUND_SIGMA_AT_M ahead (a road rising
at 3 % is 0.3 m above a level plane 10 m ahead). D is the camera's height over its plane,
read from the ground homography itself (:func:`camera_height_m`), so a free homography
without a mount (the paper's cameras) gets it too.
"""

from __future__ import annotations

import numpy as np

from app.core.types import F64
from app.geometry.camera import CameraGeometry

#: The distance at which ``ground_sigma_m`` is the σ of the ground's offset, metres.
GROUND_SIGMA_AT_M = 10.0


def off_plane_height_sigma(
    height_m: F64, distance_m: F64, geometry: CameraGeometry, ground_sigma_m: float
) -> F64:
    """(N,) σ of each height (m) from the ground's unknown offset off the plane at its foot.

    height_m, distance_m: (N,) the heights and the feet's depths, m; ground_sigma_m: σ of
    the ground's offset GROUND_SIGMA_AT_M ahead, m (0: none). NaN heights give NaN.
    """
    if not (np.isfinite(ground_sigma_m) and ground_sigma_m >= 0.0):
        raise ValueError(f"ground_sigma_m must be a finite number >= 0, got {ground_sigma_m}")
    h = np.asarray(height_m, np.float64).reshape(-1)
    z = np.asarray(distance_m, np.float64).reshape(-1)
    if ground_sigma_m == 0.0:
        return np.where(np.isfinite(h), 0.0, np.nan)
    drop = camera_height_m(geometry)
    sigma_ground = ground_sigma_m * np.abs(z) / GROUND_SIGMA_AT_M
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.abs(h) * sigma_ground / drop
    return np.where(np.isfinite(out), out, np.nan)


def camera_height_m(geometry: CameraGeometry) -> float:
    """The camera's height over its ground plane, m, from the homography: the plane's
    ground-to-ray map is λ·[r1 r2 t] (the plane's axes and origin in camera coordinates),
    and the camera centre −Rᵀt lies r3·t off the plane (r3 = r1 × r2)."""
    m = np.linalg.inv(geometry.ray_to_ground)
    scale = 0.5 * (np.linalg.norm(m[:, 0]) + np.linalg.norm(m[:, 1]))
    r1, r2 = m[:, 0] / np.linalg.norm(m[:, 0]), m[:, 1] / np.linalg.norm(m[:, 1])
    return float(abs(np.cross(r1, r2) @ (m[:, 2] / scale)))

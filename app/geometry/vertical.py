"""The vertical-height kernel: the exact height of upright objects over a rigid ground.

Shared by HE-Net's ``vertical`` method (`app.geometry.henet`) and by the calibration
uncertainty (`app.geometry.uncertainty`), which differentiates it with respect to the mount.
"""

from __future__ import annotations

import numpy as np

from app.core.types import F64


def vertical_heights(r_foot: F64, r_head: F64, up: F64, camera_height_m: float
                     ) -> tuple[F64, F64, F64]:
    """Heights of M foot/head ray pairs over the ground plane below the camera.

    r_foot, r_head: (M, 3) camera rays K⁻¹ (u, v, 1)ᵀ of undistorted pixels; up: (3,) unit
    ground normal in camera coordinates (pointing up, away from the ground);
    camera_height_m: the camera's height over the plane.

    The foot ray meets the plane at X_f; the height is the distance along ``up`` from X_f to
    the point of the vertical X_f + λ·up closest to the head ray. Returns (height (M,) m,
    x_foot (M, 3) the foot on the ground in camera coordinates, s_head (M,) the head ray's
    parameter at that closest point: ≤ 0 where the head is behind the camera). Rows whose
    foot ray does not descend (r_foot·up ≥ 0, the foot on or above the horizon) get a
    mirrored, meaningless foot: callers mask them.
    """
    down = r_foot @ up
    above = down >= 0.0
    x_foot = (camera_height_m / np.where(above, -1.0, -down))[:, None] * r_foot
    # Minimise |s·r_h − (X_f + λ·up)|² over (s, λ), using up·X_f = −h on the ground;
    # the denominator |r_h|² − (r_h·up)² is > 0 unless the head ray runs along the normal.
    b = r_head @ up
    denom = np.einsum("ij,ij->i", r_head, r_head) - b * b
    s_head = ((np.einsum("ij,ij->i", r_head, x_foot) + b * camera_height_m)
              / np.where(denom > 0, denom, np.nan))
    return b * s_head + camera_height_m, x_foot, s_head

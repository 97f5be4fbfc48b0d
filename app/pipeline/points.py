"""Measuring given head/foot points, no detector: the forensic use (points clicked on a frame).

Shared by ``mohe estimate --points CSV`` and ``POST /measure``: one JSON object per pair with
the same fields as an ``/estimate`` object's measurement (``height_m``, its σ and parts,
``distance_m``, ``ground_xz_m``, ``reason``, the undistorted ``foot_px``/``head_px``).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from app.core.errors import InvalidOption

if TYPE_CHECKING:
    from app.camera.profile import CameraProfile
    from app.core.choices import MethodChoice



def _number(value: float, digits: int) -> float | None:
    return round(value, digits) if math.isfinite(value) else None


def measure_points(
    profile: CameraProfile,
    head_px: npt.ArrayLike,
    foot_px: npt.ArrayLike,
    *,
    method: MethodChoice = "auto",
    sigma_px: float | None = None,
    frame_size: tuple[int, int] | None = None,
) -> tuple[str, list[dict[str, Any]]]:
    """(method used, one result per pair) for (N, 2) head and foot points in raw pixels of
    a frame of ``frame_size`` (w, h; default the profile's image size).

    InvalidOption (422) for a method the camera's ground does not allow, a bad sigma_px or
    a frame size that does not fit the camera.
    """
    from app.geometry.henet import estimate_heights_from_points
    from app.pipeline.plan import fit_geometry

    geometry = (profile.geometry() if frame_size is None
                else fit_geometry(profile, int(frame_size[0]), int(frame_size[1])))
    try:
        est = estimate_heights_from_points(foot_px, head_px, geometry, method=method,
                                           sigma_px=sigma_px)
    except ValueError as exc:
        raise InvalidOption(str(exc)) from exc
    objects = []
    for i in range(len(est)):
        valid = est.reason[i] is None
        ground = est.ground_xz_m[i]
        objects.append({
            "foot_px": [_number(float(v), 2) for v in est.foot_px[i]],
            "head_px": [_number(float(v), 2) for v in est.head_px[i]],
            "in_roi": bool(est.in_roi[i]),
            "distance_m": _number(float(est.distance_m[i]), 4),
            "ground_xz_m": ([round(float(v), 4) for v in ground]
                            if np.isfinite(ground).all() else None),
            "height_m": _number(float(est.height_m[i]), 4) if valid else None,
            "height_sigma_m": _number(float(est.height_sigma_m[i]), 4) if valid else None,
            "height_sigma_pixel_m": (_number(float(est.height_sigma_pixel_m[i]), 4)
                                     if valid else None),
            "height_sigma_calibration_m": (_number(float(est.height_sigma_calibration_m[i]), 4)
                                           if valid else None),
            "reason": est.reason[i],
        })
    return est.method, objects

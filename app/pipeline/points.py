"""Measuring given head/foot points, no detector: the forensic use (points clicked on a frame).

Shared by ``mohe estimate --points CSV`` and ``POST /measure``: one JSON object per pair with
the same fields as an ``/estimate`` object's measurement (``height_m``, its σ and parts,
``distance_m``, ``ground_xz_m``, ``reason``, the undistorted ``foot_px``/``head_px``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy.typing as npt

from app.core.errors import InvalidOption

if TYPE_CHECKING:
    from app.camera.profile import CameraProfile
    from app.core.choices import MethodChoice
    from app.geometry.henet import HeightEstimates


def measure_points(
    profile: CameraProfile,
    head_px: npt.ArrayLike,
    foot_px: npt.ArrayLike,
    *,
    method: MethodChoice = "auto",
    sigma_px: float | None = None,
    frame_size: tuple[int, int] | None = None,
) -> HeightEstimates:
    """The heights of (N, 2) head and foot points in raw pixels of a frame of
    ``frame_size`` (w, h; default the profile's image size), with the method used; written
    as JSON by `app.pipeline.result_json.points_to_dict`.

    InvalidOption (422) for a method the camera's ground does not allow, a bad sigma_px or
    a frame size that does not fit the camera.
    """
    from app.geometry.henet import estimate_heights_from_points
    from app.pipeline.plan import fit_geometry

    geometry = (profile.geometry() if frame_size is None
                else fit_geometry(profile, int(frame_size[0]), int(frame_size[1])))
    try:
        return estimate_heights_from_points(foot_px, head_px, geometry, method=method,
                                           sigma_px=sigma_px)
    except ValueError as exc:
        raise InvalidOption(str(exc)) from exc

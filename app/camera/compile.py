"""A camera profile compiled to the numpy `CameraGeometry` HE-Net runs on.

This is where a marker table is fitted (the free homography and the rigid PnP pose); a
homography, mount or plane ground is turned into matrices directly.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np

from app.core.types import F64
from app.geometry.calibrated import FittedCalibration
from app.geometry.camera import CameraGeometry, DistortionModel
from app.geometry.fitting import fit_markers
from app.geometry.pose import GroundPose

# What compiling reads of a profile (`app.camera.profile`), as read-only shapes: the schema
# depends on this module, never the other way round.


class MountSpec(Protocol):
    @property
    def height_m(self) -> float: ...
    @property
    def pitch_deg(self) -> float: ...
    @property
    def roll_deg(self) -> float: ...


class MarkerSpec(Protocol):
    @property
    def u(self) -> float: ...
    @property
    def v(self) -> float: ...
    @property
    def x(self) -> float: ...
    @property
    def z(self) -> float: ...


class GroundSpec(Protocol):
    @property
    def homography(self) -> Sequence[Sequence[float]] | None: ...
    @property
    def camera_position(self) -> Sequence[float] | None: ...
    @property
    def markers(self) -> Sequence[MarkerSpec] | None: ...
    @property
    def ransac_threshold_m(self) -> float | None: ...
    @property
    def pnp_threshold_px(self) -> float | None: ...
    @property
    def mount(self) -> MountSpec | None: ...
    @property
    def plane(self) -> Sequence[float] | None: ...


class _Matrix(Protocol):
    def matrix(self) -> F64: ...


class _Fitted(Protocol):
    def fitted(self) -> FittedCalibration: ...


class _Lens(Protocol):
    @property
    def model(self) -> DistortionModel: ...
    @property
    def coefficients(self) -> Sequence[float]: ...


class ProfileSpec(Protocol):
    @property
    def image_size(self) -> tuple[int, int]: ...
    @property
    def intrinsics(self) -> _Matrix: ...
    @property
    def distortion(self) -> _Lens: ...
    @property
    def ground(self) -> GroundSpec: ...
    @property
    def roi(self) -> Sequence[tuple[float, float]] | None: ...
    @property
    def sigma_px(self) -> float: ...
    @property
    def calibration(self) -> _Fitted | None: ...


def ground_pose(ground: GroundSpec) -> GroundPose | None:
    """The rigid ground pose of a mount or plane ground (None for the other two kinds)."""
    if ground.mount is not None:
        m = ground.mount
        return GroundPose.from_mount(m.height_m, m.pitch_deg, m.roll_deg)
    if ground.plane is not None:
        return GroundPose.from_plane(np.array(ground.plane, dtype=np.float64))
    return None


def compile_profile(profile: ProfileSpec) -> CameraGeometry:
    """Fit or convert the profile's ground and build its geometry (raises ValueError)."""
    K = profile.intrinsics.matrix()
    model = profile.distortion.model
    coeffs = np.array(profile.distortion.coefficients, dtype=np.float64)
    g = profile.ground
    position = None if g.camera_position is None else np.array(g.camera_position, float)
    pose = ground_pose(g)
    survey = None
    if g.homography is not None:
        H = np.array(g.homography, dtype=np.float64)
    elif g.markers is not None:
        fit = fit_markers(
            np.array([[m.u, m.v] for m in g.markers]),
            np.array([[m.x, m.z] for m in g.markers]),
            K, model, coeffs,
            threshold_m=g.ransac_threshold_m or 0.1,
            threshold_px=g.pnp_threshold_px or 4.0,
        )
        H, pose = fit.homography.homography, fit.pose.ground
        survey = H
        if position is None:
            position = -fit.pose.camera_xz_m
    else:
        assert pose is not None
        H = pose.image_to_ground(K)
    return CameraGeometry(
        image_size=profile.image_size,
        K=K,
        distortion_model=model,
        distortion=coeffs,
        homography=H,
        camera_position=np.zeros(2) if position is None else position,
        pose=pose,
        roi=None if profile.roi is None else np.array(profile.roi, dtype=np.float64),
        sigma_px=profile.sigma_px,
        survey_homography=survey,
        calibration=None if profile.calibration is None else profile.calibration.fitted(),
    )

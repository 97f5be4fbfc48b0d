"""What the calibration page reads and writes: a camera's overlay geometry, its ROI, markers.

GET /cameras/{id}/geometry: the ground grid, horizon, ROI and markers in image pixels.
PUT /cameras/{id}/roi: a new ROI (clicked on the frame), saved into the profile file.
POST /cameras/{id}/markers: fit ground markers, show residuals, optionally save them.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Request
from pydantic import BaseModel, Field

from app.api.changes import change
from app.api.deps import Authorized, Service
from app.api.runtime import runtime_of
from app.calibration.ground_grid import ground_grid, ground_to_image, horizon
from app.camera.edit import ProfileChangeError, apply_change
from app.camera.profile import CameraProfile
from app.camera.store import save_profile
from app.core.errors import MoheError
from app.geometry.camera import distort_points
from app.geometry.fitting import fit_markers
from app.pipeline.camera_registry import CameraEntry
from app.pipeline.service import MeasureService

router = APIRouter(prefix="/cameras", tags=["calibration"], dependencies=[Authorized])

Point = tuple[float, float]


class InvalidProfileChange(MoheError):
    """The change would make an invalid profile; the running camera keeps its old one (422)."""

    status = 422
    code = "invalid_profile"


class PoorFit(MoheError):
    """The markers do not determine a ground (422), as `mohe calibrate markers` refuses."""

    status = 422
    code = "poor_fit"


class ProfileNotWritable(MoheError):
    """The profile file cannot be written (409); the running camera is unchanged."""

    status = 409
    code = "profile_not_writable"


class RoiChange(BaseModel):
    """A new ROI; ``space`` says where the points were taken: ``image`` = clicked on the
    frame as captured (undistorted here before saving), ``undistorted`` = already in the
    profile's ROI space. ``roi`` null removes the ROI (the whole frame is measured)."""

    roi: Annotated[list[Point], Field(min_length=3, max_length=256)] | None
    space: Literal["image", "undistorted"] = "image"


class MarkerIn(BaseModel):
    u: float = Field(description="pixel column in the frame as captured")
    v: float = Field(description="pixel row in the frame as captured")
    x: float = Field(description="ground x (right), m")
    z: float = Field(description="ground z (forward), m")


class MarkerFitRequest(BaseModel):
    markers: Annotated[list[MarkerIn], Field(max_length=512)]
    threshold_m: float = Field(0.1, gt=0, description="homography RANSAC threshold, m")
    threshold_px: float = Field(4.0, gt=0, description="PnP RANSAC threshold, px")
    save: bool = Field(False, description="write the markers as the profile's ground")


def _polyline(points: np.ndarray) -> list[list[float]]:
    return np.round(points, 1).tolist()  # type: ignore[no-any-return]


def _entry(service: MeasureService, camera_id: str) -> tuple[CameraEntry, CameraProfile]:
    """The camera and its profile: 404 unknown, 503 in error or not ready yet."""
    entry = service.camera(camera_id)
    assert entry.profile is not None  # service.camera refuses cameras in error
    return entry, entry.profile


def overlay(profile: CameraProfile) -> dict[str, Any]:
    """The overlay of ``mohe calibrate check`` as polylines in original image pixels."""
    geometry = profile.geometry()
    step, lines = ground_grid(geometry)
    roi_px = None
    if geometry.roi is not None:
        roi_px = _polyline(distort_points(geometry.roi, geometry.K, geometry.distortion_model,
                                          geometry.distortion))
    markers: list[dict[str, Any]] = []
    if profile.ground.markers:
        xz = np.array([[m.x, m.z] for m in profile.ground.markers])
        reproj, ok = ground_to_image(geometry, xz)
        for marker, px, good in zip(profile.ground.markers, reproj, ok, strict=True):
            markers.append({"u": marker.u, "v": marker.v, "x": marker.x, "z": marker.z,
                            "reprojected_px": _polyline(px) if good else None})
    pose = geometry.pose
    return {
        "camera": profile.id,
        "image_size": list(geometry.image_size),
        "ground": profile.ground.kind,
        "default_method": geometry.default_method,
        "pose": None if pose is None else {
            "height_m": round(pose.height_m, 4), "pitch_deg": round(pose.pitch_deg, 3),
            "roll_deg": round(pose.roll_deg, 3),
        },
        "grid_step_m": step,
        "grid": [
            {"axis": g.axis, "value_m": g.value_m, "segments": [_polyline(s) for s in g.segments]}
            for g in lines
        ],
        "horizon_px": _polyline(horizon(geometry)),
        "roi": profile.roi,
        "roi_px": roi_px,
        "markers": markers,
    }


class ProfileChanged(MoheError):
    """The camera's profile changed while this edit was made from it (409)."""

    status = 409
    code = "profile_changed"


async def replace_profile(
    request: Request, service: MeasureService, entry: CameraEntry, make: Callable[[], CameraProfile]
) -> CameraProfile:
    """Build the new profile with ``make`` and write it over the camera's file (atomically,
    the old one kept in the history), through the service's one change at a time; the
    folder is then reloaded, so streams and sources measure their next frame with it.
    409 when the file cannot be written or the camera changed since ``entry`` was read."""
    if entry.path is None:
        raise ProfileNotWritable(f"camera {entry.id!r} was not loaded from a file")
    path = entry.path

    def write() -> CameraProfile:
        if service.cameras.get(entry.id) is not entry:
            raise ProfileChanged(f"camera {entry.id!r} was changed or removed meanwhile; "
                                 "read it again and repeat the edit")
        profile = make()
        try:
            save_profile(profile, path, backup=True, keep=service.settings.profile_history)
        except OSError as exc:
            raise ProfileNotWritable(
                f"cannot write {path.name} ({exc.strerror}); is the calibrations folder "
                "mounted read-only?"
            ) from exc
        return profile

    return (await change(runtime_of(request), service, write)).result


def changed(profile: CameraProfile, **change: Any) -> CameraProfile:
    """A validated, compiled copy of ``profile`` with ``change`` (`apply_change`: a new
    ground drops the covariance of the old one); 422 naming the field."""
    try:
        return apply_change(profile, change).profile
    except ProfileChangeError as exc:
        raise InvalidProfileChange(str(exc)) from exc


@router.get("/{camera_id}/geometry", summary="Ground grid, horizon, ROI and markers in pixels")
async def get_geometry(camera_id: str, service: Service) -> dict[str, Any]:
    _, profile = _entry(service, camera_id)
    return overlay(profile)


@router.put("/{camera_id}/roi", summary="Replace the camera's ROI and save it into its profile")
async def put_roi(
    camera_id: str, roi_change: RoiChange, request: Request, service: Service
) -> dict[str, Any]:
    entry, profile = _entry(service, camera_id)

    def make() -> CameraProfile:
        roi: list[list[float]] | None = None
        if roi_change.roi is not None:
            points = np.asarray(roi_change.roi, dtype=np.float64)
            if roi_change.space == "image":
                points = profile.geometry().undistort(points)
            roi = np.round(points, 2).tolist()
        return changed(profile, roi=roi)

    new = await replace_profile(request, service, entry, make)
    return await asyncio.to_thread(overlay, new)


@router.post("/{camera_id}/markers", summary="Fit ground markers; with save, write them")
async def post_markers(
    camera_id: str, request: MarkerFitRequest, http: Request, service: Service
) -> dict[str, Any]:
    entry, profile = _entry(service, camera_id)
    pixels = np.array([[m.u, m.v] for m in request.markers], dtype=np.float64).reshape(-1, 2)
    ground = np.array([[m.x, m.z] for m in request.markers], dtype=np.float64).reshape(-1, 2)
    geometry = profile.geometry()
    try:
        fit = fit_markers(pixels, ground, geometry.K, geometry.distortion_model,
                          geometry.distortion, threshold_m=request.threshold_m,
                          threshold_px=request.threshold_px)
    except ValueError as exc:
        raise PoorFit(str(exc)) from exc
    h, p = fit.homography, fit.pose
    body: dict[str, Any] = {
        "markers": [
            {"u": float(u), "v": float(v), "x": float(x), "z": float(z),
             "homography_inlier": bool(h.inliers[i]),
             "homography_residual_m": round(float(h.ground_residual_m[i]), 4),
             "homography_residual_px": round(float(h.image_residual_px[i]), 2),
             "pose_inlier": bool(p.inliers[i]),
             "pose_residual_m": round(float(p.ground_residual_m[i]), 4),
             "pose_residual_px": round(float(p.image_residual_px[i]), 2)}
            for i, ((u, v), (x, z)) in enumerate(zip(pixels, ground, strict=True))
        ],
        "pose": {"height_m": round(p.ground.height_m, 4), "pitch_deg": round(p.ground.pitch_deg, 3),
                 "roll_deg": round(p.ground.roll_deg, 3)},
        "rms": {
            name: {
                "m": round(float(np.sqrt(np.mean(part.ground_residual_m[part.inliers] ** 2))), 4),
                "px": round(float(np.sqrt(np.mean(part.image_residual_px[part.inliers] ** 2))), 2),
            }
            for name, part in (("homography", h), ("pose", p)) if part.inliers.any()
        },
        "saved": False,
    }
    if request.save:
        ground_section = {
            "markers": [m.model_dump() for m in request.markers],
            "ransac_threshold_m": request.threshold_m, "pnp_threshold_px": request.threshold_px,
        }
        await replace_profile(http, service, entry,
                              lambda: changed(profile, ground=ground_section))
        body["saved"] = True
    return body

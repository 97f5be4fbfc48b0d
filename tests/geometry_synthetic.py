"""Synthetic cameras and upright objects, projected exactly with OpenCV, for the tests."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from app.geometry.camera import CameraGeometry, DistortionModel
from app.geometry.pose import GroundPose

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Scene:
    geometry: CameraGeometry
    pose: GroundPose
    foot_px: F64  # (N, 2) original (distorted) pixels
    head_px: F64
    heights_m: F64  # (N,)
    ground_xz_m: F64  # (N, 2)


def project(points_cam: F64, K: F64, dist: F64) -> F64:
    """(N, 3) camera-frame points -> (N, 2) distorted pixels (cv2.projectPoints)."""
    zero = np.zeros(3)
    px, _ = cv2.projectPoints(points_cam.reshape(-1, 1, 3), zero, zero, K, dist)
    return np.asarray(px, dtype=np.float64).reshape(-1, 2)


def make_geometry(
    K: F64, dist: F64, pose: GroundPose, size: tuple[int, int] = (1280, 720)
) -> CameraGeometry:
    """A rigid-ground geometry (homography derived from the pose, A0 = 0)."""
    model: DistortionModel = "plumb_bob" if dist.size else "none"
    return CameraGeometry(size, K, model, dist, pose.image_to_ground(K), np.zeros(2), pose)


def random_scene(
    rng: np.random.Generator,
    *,
    n_objects: int = 20,
    pitch_deg: float | None = None,
    roll_deg: float | None = None,
    distortion: bool = True,
) -> Scene:
    """A random camera (height, pitch, roll and focal length in the ranges fixed cameras
    have) and up to ``n_objects`` visible upright objects."""
    while True:
        w, h = 1280, 720
        f = rng.uniform(500, 2000)
        K = np.array(
            [
                [f, 0.0, w / 2 + rng.uniform(-30, 30)],
                [0.0, f * rng.uniform(0.99, 1.01), h / 2 + rng.uniform(-30, 30)],
                [0.0, 0.0, 1.0],
            ]
        )
        dist = (
            np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.05, 0.05),
                      rng.uniform(-1e-3, 1e-3), rng.uniform(-1e-3, 1e-3), 0.0])
            if distortion
            else np.zeros(0)
        )
        pitch = rng.uniform(-15, 15) if pitch_deg is None else pitch_deg
        roll = rng.uniform(-5, 5) if roll_deg is None else roll_deg
        pose = GroundPose.from_mount(rng.uniform(1, 3), pitch, roll)
        m = 400
        dist_m = rng.uniform(2, 60, m)
        angle = rng.uniform(-0.6, 0.6, m)
        ground = np.column_stack([dist_m * np.sin(angle), dist_m * np.cos(angle)])
        heights = rng.uniform(0.2, 2.5, m)
        foot3 = pose.ground_to_camera(ground)
        head3 = foot3 + heights[:, None] * pose.up
        # Keep objects well inside the image and inside the radius where the random lens
        # model is still one-to-one (|r| < 0.9 in normalised coordinates).
        ok = (foot3[:, 2] > 0.1) & (head3[:, 2] > 0.1)
        for p3 in (foot3, head3):
            with np.errstate(divide="ignore", invalid="ignore"):
                r = np.linalg.norm(p3[:, :2] / p3[:, 2:], axis=1)
            ok &= r < 0.9
        idx = np.flatnonzero(ok)
        if len(idx) == 0:
            continue
        foot_px = project(foot3[idx], K, dist if dist.size else np.zeros(5))
        head_px = project(head3[idx], K, dist if dist.size else np.zeros(5))
        inside = np.all((foot_px >= 0) & (foot_px < [w, h]) & (head_px >= 0) & (head_px < [w, h]),
                        axis=1)
        idx, foot_px, head_px = idx[inside], foot_px[inside], head_px[inside]
        if len(idx) == 0:
            continue
        idx, foot_px, head_px = idx[:n_objects], foot_px[:n_objects], head_px[:n_objects]
        return Scene(make_geometry(K, dist, pose, (w, h)), pose, foot_px, head_px,
                     heights[idx], ground[idx])

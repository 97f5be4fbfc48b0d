"""A rigid camera over a flat ground: where the ground plane lies in camera coordinates.

Camera coordinates are OpenCV's: x right, y down, z forward, metres. The ground is the
plane ``up · X = -height_m``: ``up`` is the unit normal pointing from the ground to the
camera's side, ``height_m`` the camera's distance above the plane.

The ground frame used for ``ground_xz_m`` has its origin on the ground straight below the
camera, z along the optical axis projected onto the ground (forward), x to the right.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from app.core.types import F64


@dataclass(frozen=True, eq=False)
class GroundPose:
    """up: (3,) unit normal of the ground in camera coordinates, towards the camera.
    height_m: camera height above the ground plane (> 0).
    right, forward: (3,) unit axes of the ground frame in camera coordinates (derived);
    ground_axes: (3, 2) the two as columns.
    """

    up: F64
    height_m: float
    right: F64 = field(init=False, repr=False)
    forward: F64 = field(init=False, repr=False)
    ground_axes: F64 = field(init=False, repr=False)

    def __post_init__(self) -> None:
        up = np.asarray(self.up, dtype=np.float64).reshape(3)
        norm = float(np.linalg.norm(up))
        if not math.isfinite(norm) or norm == 0.0:
            raise ValueError(f"ground normal must be a finite non-zero vector, got {up.tolist()}")
        if not (math.isfinite(self.height_m) and self.height_m > 0.0):
            raise ValueError(f"camera height above the ground must be > 0 m, got {self.height_m}")
        up = up / norm
        axis = np.array([0.0, 0.0, 1.0])
        forward = axis - (axis @ up) * up
        if np.linalg.norm(forward) < 1e-9:
            raise ValueError("the camera looks straight along the ground normal; no forward axis")
        forward /= np.linalg.norm(forward)
        object.__setattr__(self, "up", up)
        object.__setattr__(self, "forward", forward)
        object.__setattr__(self, "right", np.cross(forward, up))
        # (3, 2): camera vector -> (x right, z forward) on the ground, one product.
        object.__setattr__(self, "ground_axes", np.column_stack([self.right, forward]))

    @classmethod
    def from_mount(cls, height_m: float, pitch_deg: float, roll_deg: float) -> GroundPose:
        """A camera ``height_m`` above flat ground, pitched down by ``pitch_deg`` (positive =
        looking down) and rolled by ``roll_deg`` about its optical axis (positive = the
        image content turns clockwise, i.e. the camera turns anticlockwise seen from behind).
        """
        pitch, roll = math.radians(pitch_deg), math.radians(roll_deg)
        level_up = np.array([0.0, -math.cos(pitch), -math.sin(pitch)])
        c, s = math.cos(roll), math.sin(roll)
        rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return cls(up=rz @ level_up, height_m=height_m)

    @classmethod
    def from_plane(cls, plane: F64) -> GroundPose:
        """From a plane [a, b, c, d] in camera coordinates, a·x + b·y + c·z + d = 0."""
        p = np.asarray(plane, dtype=np.float64).reshape(4)
        norm = float(np.linalg.norm(p[:3]))
        if not math.isfinite(norm) or norm == 0.0:
            raise ValueError(f"plane normal (a, b, c) must be non-zero, got {p[:3].tolist()}")
        n, d = p[:3] / norm, float(p[3]) / norm
        # The camera sits at the origin: the normal pointing to its side has n·0 + d > 0.
        return cls(up=n if d > 0 else -n, height_m=abs(d))

    @classmethod
    def from_rotation_translation(cls, R: F64, t: F64) -> GroundPose:
        """From a world->camera transform X_c = R X_w + t whose world frame has the ground at
        y_w = 0 with y_w pointing down (x right, z forward on the ground)."""
        up = np.asarray(R, dtype=np.float64) @ np.array([0.0, -1.0, 0.0])
        return cls(up=up, height_m=float(-(up @ np.asarray(t, dtype=np.float64).reshape(3))))

    @property
    def pitch_deg(self) -> float:
        """Downward tilt of the optical axis from the ground plane, degrees."""
        return math.degrees(math.asin(float(np.clip(-self.up[2], -1.0, 1.0))))

    @property
    def roll_deg(self) -> float:
        """Rotation about the optical axis (same sign as `from_mount`), degrees."""
        return math.degrees(math.atan2(float(self.up[0]), float(-self.up[1])))

    def ground_to_camera(self, ground_xz_m: F64) -> F64:
        """(N, 2) ground points (x right, z forward, origin below the camera) -> (N, 3)."""
        g = np.asarray(ground_xz_m, dtype=np.float64).reshape(-1, 2)
        return g[:, :1] * self.right + g[:, 1:] * self.forward - self.height_m * self.up

    def image_to_ground(self, K: F64) -> F64:
        """The 3x3 homography undistorted pixels -> ground (x, z) that this pose implies."""
        ground_to_image = K @ np.column_stack([self.right, self.forward, -self.height_m * self.up])
        H: F64 = np.linalg.inv(ground_to_image)
        return H / float(np.linalg.norm(H))

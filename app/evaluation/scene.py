"""A rendered scene: a camera over textured ground with one person standing on it.

Used where the project needs frames of its own (no licence ties, the same on every run):
the benchmark frame (``bench._frames``) and the calibration frames of the INT8 detector
(``app.detection.quantize``). The frame is rendered from a camera profile with the public
geometry API; the person is scikit-image's astronaut photo cut out and stood upright.
"""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt
from skimage import data as skdata

from app.geometry.profile import CameraProfile

UInt8Image = npt.NDArray[np.uint8]

#: Where the person in scikit-image's astronaut photo is (x1, y1, x2, y2 px).
_PERSON_BOX = (14, 14, 364, 507)


def render_frame(
    profile: CameraProfile, *, distance_m: float = 7.0, height_m: float = 1.75
) -> UInt8Image:
    """BGR (H, W, 3) uint8: noisy checkerboard ground, sky, and a person ``height_m`` tall
    standing ``distance_m`` straight ahead (drawn as an upright cut-out, foot on the ground)."""
    geo = profile.geometry()
    assert geo.pose is not None, "the bench profile has a rigid mount"
    width, height = geo.image_size
    pose = geo.pose
    # Ground texture: 2000 px over 80 m x 80 m, (i, j) -> ground (x, z) = (i/s - 40, 80 - j/s).
    span_m, side_px = 80.0, 2000
    s = side_px / span_m
    rng = np.random.default_rng(7)
    board = (np.indices((40, 40)).sum(axis=0) % 2).astype(np.uint8) * 60 + 80
    tex = cv2.resize(board, (side_px, side_px), interpolation=cv2.INTER_NEAREST)
    tex = np.clip(tex + rng.normal(0, 12, tex.shape), 0, 255).astype(np.uint8)
    tex_to_ground = np.array([[1 / s, 0, -span_m / 2], [0, -1 / s, span_m], [0, 0, 1]])
    ground_to_image = geo.K @ np.column_stack(
        [pose.right, pose.forward, -pose.height_m * pose.up]
    )
    warp = ground_to_image @ tex_to_ground
    frame = np.full((height, width, 3), (200, 170, 120), np.uint8)
    ground = cv2.warpPerspective(cv2.cvtColor(tex, cv2.COLOR_GRAY2BGR), warp, (width, height))
    mask = cv2.warpPerspective(np.full(tex.shape, 255, np.uint8), warp, (width, height)) > 0
    frame[mask] = ground[mask]
    # The person: foot and head projected, the cut-out scaled to that pixel height.
    foot = pose.ground_to_camera(np.array([[0.0, distance_m]]))[0]
    points = np.stack([foot, foot + height_m * pose.up]) @ geo.K.T
    (foot_u, foot_v), (_, head_v) = points[:, :2] / points[:, 2:]
    x1, y1, x2, y2 = _PERSON_BOX
    photo = skdata.astronaut()  # type: ignore[no-untyped-call]  # scikit-image is untyped
    cut = cv2.cvtColor(photo, cv2.COLOR_RGB2BGR)[y1:y2, x1:x2]
    tall_px = round(float(foot_v - head_v))
    wide_px = round(tall_px * cut.shape[1] / cut.shape[0])
    left, top = round(float(foot_u) - wide_px / 2), round(float(head_v))
    frame[top : top + tall_px, left : left + wide_px] = cv2.resize(
        cut, (wide_px, tall_px), interpolation=cv2.INTER_AREA
    )
    return frame

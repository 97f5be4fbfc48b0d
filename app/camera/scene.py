"""A rendered scene: a camera over textured ground with one person standing on it.

Used where the project needs frames of its own (no licence ties, the same on every run):
the benchmark frame (``bench._frames``) and the calibration frames of the INT8 detector
(``app.models.quantize``). The frame is rendered from a camera profile with the public
geometry API; the person is the astronaut photo (Eileen Collins, NASA, public domain; the one
scikit-image ships as ``skimage.data.astronaut``) cut out to ``person.png`` beside this module,
so rendering needs OpenCV and numpy only, and stood upright.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

import cv2
import numpy as np

from app.camera.profile import CameraProfile
from app.core.types import U8

#: The person: rows 14-506, columns 14-363 of the 512x512 astronaut photo, BGR, lossless.
_PERSON_PNG = Path(__file__).with_name("person.png")


@cache
def _person() -> U8:
    """The (493, 350, 3) uint8 BGR cut-out of the person, read once, read-only."""
    cut = cv2.imread(str(_PERSON_PNG), cv2.IMREAD_COLOR)
    if cut is None:
        raise FileNotFoundError(f"{_PERSON_PNG}: the rendered scene's person image is missing")
    person: U8 = np.asarray(cut, dtype=np.uint8)
    person.setflags(write=False)
    return person


#: The ground texture's side, px.
_GROUND_PX = 2000


@cache
def _ground_texture() -> U8:
    """The (2000, 2000, 3) uint8 BGR ground: a grey checkerboard with noise of a fixed seed,
    made once (its noise is most of a frame's rendering), read-only."""
    rng = np.random.default_rng(7)
    board = (np.indices((40, 40)).sum(axis=0) % 2).astype(np.uint8) * 60 + 80
    tex = cv2.resize(board, (_GROUND_PX, _GROUND_PX), interpolation=cv2.INTER_NEAREST)
    tex = np.clip(tex + rng.normal(0, 12, tex.shape), 0, 255).astype(np.uint8)
    ground: U8 = np.asarray(cv2.cvtColor(tex, cv2.COLOR_GRAY2BGR), dtype=np.uint8)
    ground.setflags(write=False)
    return ground


def render_frame(
    profile: CameraProfile, *, distance_m: float = 7.0, height_m: float = 1.75
) -> U8:
    """BGR (H, W, 3) uint8: noisy checkerboard ground, sky, and a person ``height_m`` tall
    standing ``distance_m`` straight ahead (drawn as an upright cut-out, foot on the ground)."""
    geo = profile.geometry()
    assert geo.pose is not None, "the bench profile has a rigid mount"
    width, height = geo.image_size
    pose = geo.pose
    # Ground texture: 2000 px over 80 m x 80 m, (i, j) -> ground (x, z) = (i/s - 40, 80 - j/s).
    span_m, side_px = 80.0, _GROUND_PX
    s = side_px / span_m
    tex = _ground_texture()
    tex_to_ground = np.array([[1 / s, 0, -span_m / 2], [0, -1 / s, span_m], [0, 0, 1]])
    ground_to_image = geo.K @ np.column_stack(
        [pose.right, pose.forward, -pose.height_m * pose.up]
    )
    warp = ground_to_image @ tex_to_ground
    frame = np.full((height, width, 3), (200, 170, 120), np.uint8)
    ground = cv2.warpPerspective(tex, warp, (width, height))
    mask = cv2.warpPerspective(np.full(tex.shape[:2], 255, np.uint8), warp, (width, height)) > 0
    frame[mask] = ground[mask]
    # The person: foot and head projected, the cut-out scaled to that pixel height.
    foot = pose.ground_to_camera(np.array([[0.0, distance_m]]))[0]
    points = np.stack([foot, foot + height_m * pose.up]) @ geo.K.T
    (foot_u, foot_v), (_, head_v) = points[:, :2] / points[:, 2:]
    cut = _person()
    tall_px = round(float(foot_v - head_v))
    wide_px = round(tall_px * cut.shape[1] / cut.shape[0])
    left, top = round(float(foot_u) - wide_px / 2), round(float(head_v))
    frame[top : top + tall_px, left : left + wide_px] = cv2.resize(
        cut, (wide_px, tall_px), interpolation=cv2.INTER_AREA
    )
    return frame

"""Synthetic frames whose truth is known: a textured ground plane and scikit-image's
astronaut cut out and stood upright at a known distance with a known height."""

from __future__ import annotations

from functools import cache

import cv2
import numpy as np
import numpy.typing as npt
from skimage import data as skdata

from app.camera.profile import CameraProfile

#: The person box NanoDet finds in the astronaut photo, used as the cut-out.
ASTRONAUT_BOX = (14, 14, 364, 507)


@cache
def _astronaut() -> npt.NDArray[np.uint8]:
    rgb: npt.NDArray[np.uint8] = skdata.astronaut()  # type: ignore[no-untyped-call]
    bgr = np.ascontiguousarray(rgb[:, :, ::-1])
    bgr.setflags(write=False)
    return bgr


def astronaut_bgr() -> npt.NDArray[np.uint8]:
    """The 512×512 astronaut photo (public-domain NASA image bundled with scikit-image), a
    copy the caller may change."""
    return _astronaut().copy()


@cache
def _ground_texture(size_px: int, metres: float) -> tuple[npt.NDArray[np.uint8], float]:
    """A grey checkerboard with noise: ``size_px`` square covering ``metres`` of ground
    (made once per size: every frame of every test draws the same one, read-only)."""
    rng = np.random.default_rng(7)
    cells = 40
    board = (np.indices((cells, cells)).sum(axis=0) % 2).astype(np.uint8) * 60 + 80
    tex = cv2.resize(board, (size_px, size_px), interpolation=cv2.INTER_NEAREST)
    tex = np.clip(tex + rng.normal(0, 12, tex.shape), 0, 255).astype(np.uint8)
    bgr = cv2.cvtColor(tex, cv2.COLOR_GRAY2BGR)
    bgr.setflags(write=False)
    return bgr, size_px / metres


def render_person(
    profile: CameraProfile, *, distance_m: float, height_m: float, lateral_m: float = 0.0
) -> npt.NDArray[np.uint8]:
    """A frame of ``profile``'s camera (rigid ground, no distortion) with the astronaut
    cut-out standing on the ground ``distance_m`` ahead and ``lateral_m`` right, ``height_m``
    tall. Returns BGR (H, W, 3) uint8."""
    return render_people(profile, [(distance_m, height_m, lateral_m)])


def render_people(
    profile: CameraProfile, people: list[tuple[float, float, float]]
) -> npt.NDArray[np.uint8]:
    """As `render_person` with several cut-outs, each (distance_m, height_m, lateral_m),
    drawn far to near so nearer ones cover farther ones."""
    geo = profile.geometry()
    assert geo.pose is not None and geo.distortion_model == "none"
    width, height = geo.image_size
    K = geo.K
    # Ground: texture pixel (i, j) <-> ground (x, z) = (i / s - span / 2, span + 1 - j / s).
    span = 80.0
    tex, s = _ground_texture(2000, span)
    n = tex.shape[0]
    # From 1 m ahead: the ground point right below the camera has no image for a level camera.
    tex_to_ground = np.array([[1 / s, 0, -span / 2], [0, -1 / s, span + 1.0], [0, 0, 1]])
    ground_to_image = K @ np.column_stack(
        [geo.pose.right, geo.pose.forward, -geo.pose.height_m * geo.pose.up]
    )
    frame = np.full((height, width, 3), (200, 170, 120), np.uint8)  # sky
    ground = cv2.warpPerspective(tex, ground_to_image @ tex_to_ground, (width, height))
    mask = cv2.warpPerspective(
        np.full((n, n), 255, np.uint8), ground_to_image @ tex_to_ground, (width, height)
    )
    frame[mask > 0] = ground[mask > 0]
    # Each billboard: a vertical plane facing the camera, spanning the cut-out's aspect.
    x1, y1, x2, y2 = ASTRONAUT_BOX
    cut = _astronaut()[y1:y2, x1:x2]
    for distance_m, height_m, lateral_m in sorted(people, key=lambda p: -p[0]):
        half_w = 0.5 * height_m * cut.shape[1] / cut.shape[0]
        foot = geo.pose.ground_to_camera(np.array([[lateral_m, distance_m]]))[0]
        right, up = geo.pose.right, geo.pose.up
        corners_3d = np.array([
            foot - half_w * right + height_m * up,  # top-left
            foot + half_w * right + height_m * up,  # top-right
            foot + half_w * right,                  # bottom-right
            foot - half_w * right,                  # bottom-left
        ])
        proj = corners_3d @ K.T
        corners_px = (proj[:, :2] / proj[:, 2:]).astype(np.float32)
        src = np.array(
            [[0, 0], [cut.shape[1], 0], [cut.shape[1], cut.shape[0]], [0, cut.shape[0]]],
            np.float32,
        )
        warp = cv2.getPerspectiveTransform(src, corners_px)
        person = cv2.warpPerspective(cut, warp, (width, height), flags=cv2.INTER_AREA)
        pmask = cv2.warpPerspective(np.full(cut.shape[:2], 255, np.uint8), warp, (width, height))
        frame[pmask > 127] = person[pmask > 127]
    return frame


def scene_profile(pitch_deg: float = 4.0, *, scale: float = 1.0) -> CameraProfile:
    """A 1280×720 camera 1.5 m above flat ground, pitched down by ``pitch_deg``; ``scale``
    gives the same view at another size (0.5: 640×360, a quarter of the pixels to decode
    and detect, where the size is not what a test is about)."""
    width, height = round(1280 * scale), round(720 * scale)
    focal = 1000.0 * scale
    return CameraProfile.model_validate({
        "id": "scene",
        "image_size": [width, height],
        "intrinsics": {"fx": focal, "fy": focal, "cx": width / 2, "cy": height / 2},
        "distortion": {"model": "none", "coefficients": []},
        "ground": {"mount": {"height_m": 1.5, "pitch_deg": pitch_deg, "roll_deg": 0.0}},
        "classes": ["person"],
    })


def encode(bgr: npt.NDArray[np.uint8], ext: str = ".jpg") -> bytes:
    """Encoded image bytes."""
    ok, buf = cv2.imencode(ext, bgr)
    assert ok
    return bytes(buf)

"""Synthetic walks for the walk calibration: random cameras and people seen by them.

Used by ``bench.bench_walk`` and the tests of ``app.calibration.walk``. A camera is a mount
(height, pitch, roll), a focal length and one radial coefficient (``kappa``: the share by
which the half diagonal moves, k1 · (R / f)², negative for barrel) over flat ground; a
person is a vertical segment from a ground point to ``height_m`` above it (plus a per-frame
posture and gait scatter), projected exactly; noise is Gaussian on every head and foot
coordinate; outliers are pairs a detector gets wrong.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.calibration.lens import centred_k
from app.calibration.walk import predict_head_px, radial_distort
from app.geometry.pose import GroundPose

F64 = npt.NDArray[np.float64]
IMAGE_SIZE = (1920, 1080)


@dataclass(frozen=True)
class Camera:
    """image_size (w, h) px; K (3, 3); pose; the mount's numbers for the tables."""

    image_size: tuple[int, int]
    K: F64
    pose: GroundPose
    height_m: float
    pitch_deg: float
    roll_deg: float
    kappa: float = 0.0

    @property
    def focal_px(self) -> float:
        return float(self.K[0, 0])

    @property
    def radius_px(self) -> float:
        return 0.5 * math.hypot(*self.image_size)

    @property
    def k1(self) -> float:
        """OpenCV's k1 of the camera's lens."""
        return self.kappa * (self.focal_px / self.radius_px) ** 2

    def distort(self, px: F64) -> F64:
        """Ideal pinhole pixels (N, 2) -> pixels through the camera's lens."""
        if self.kappa == 0.0:
            return px
        return radial_distort(px, (float(self.K[0, 2]), float(self.K[1, 2])), self.radius_px,
                              self.kappa)


@dataclass(frozen=True)
class Walk:
    """head_px, foot_px (N, 2) observed pixels; height_m (N,) true heights; outlier (N,)."""

    head_px: F64
    foot_px: F64
    height_m: F64
    outlier: npt.NDArray[np.bool_]


def random_camera(rng: np.random.Generator, image_size: tuple[int, int] = IMAGE_SIZE) -> Camera:
    """Height 2–10 m, pitch 5–40° down, roll ±5°, focal 600–2500 px (fixed cameras' ranges)."""
    h, pitch, roll = rng.uniform(2, 10), rng.uniform(5, 40), rng.uniform(-5, 5)
    K = centred_k(float(rng.uniform(600, 2500)), image_size)
    return Camera(image_size, K, GroundPose.from_mount(h, pitch, roll), h, pitch, roll)


def _ground_rays(camera: Camera, px: F64) -> tuple[F64, F64]:
    """Undistorted pixels (N, 2) -> their rays K⁻¹·(u, v, 1) (N, 3) and the factor (N,) that
    puts each ray on the ground (the foot there is factor × ray, metres in the camera's
    frame); inf where the ray does not go down to the ground."""
    K_inv = np.linalg.inv(camera.K)
    rays = px @ K_inv[:, :2].T + K_inv[:, 2]
    down = rays @ camera.pose.up
    ahead = down < 0
    return rays, np.where(ahead, camera.pose.height_m / np.where(ahead, -down, 1.0), np.inf)


def _seen_whole(camera: Camera, foot_px: F64, head_px: F64,
                min_height_px: float) -> npt.NDArray[np.bool_]:
    """(N,) whether a person from ``foot_px`` to ``head_px`` (undistorted, (N, 2)) has the
    head inside the image and stands at least ``min_height_px`` tall."""
    w = camera.image_size[0]
    return np.asarray((head_px[:, 0] >= 0) & (head_px[:, 0] <= w - 1) & (head_px[:, 1] >= 0)
                      & (foot_px[:, 1] - head_px[:, 1] >= min_height_px), dtype=np.bool_)


def visible_walk(
    rng: np.random.Generator,
    camera: Camera,
    n: int,
    height_m: float | F64,
    *,
    noise_px: float = 1.5,
    posture_m: float = 0.0,
    outlier_share: float = 0.0,
    max_distance_m: float = 60.0,
    min_height_px: float = 25.0,
    foot_rows: tuple[float, float] = (1.0 / 3.0, 1.0),
) -> Walk:
    """``n`` observations of people standing where the camera sees them whole.

    Feet are drawn over the image's rows ``foot_rows`` (shares of the height; the lower two
    thirds by default) and kept when on the ground ahead
    (closer than ``max_distance_m``), the head is inside the frame and the person at least
    ``min_height_px`` tall. A share ``outlier_share`` of the rows is replaced by a detector's
    mistakes: a head 15–80 px off, a box cut to 55–85 % of the person, or a random pair.
    ``posture_m``: each frame's head stands that much (σ, metres) above or below the
    person's height (gait bob and posture). Heads and feet are seen through the lens.
    """
    w, h = camera.image_size
    heights = np.broadcast_to(np.asarray(height_m, dtype=np.float64), (n,)).copy()
    head = np.zeros((0, 2))
    foot = np.zeros((0, 2))
    kept_heights = np.zeros(0)
    for _ in range(200):
        if len(foot) >= n:
            break
        m = 4 * n
        lo, hi = (h / 3, h - 1) if foot_rows == (1.0 / 3.0, 1.0) else (
            foot_rows[0] * h, min(foot_rows[1] * h, h - 1))
        px = np.column_stack([rng.uniform(0, w - 1, m), rng.uniform(lo, hi, m)])
        rays, depth = _ground_rays(camera, px)
        ok = np.isfinite(depth) & (depth * np.linalg.norm(rays, axis=1) < max_distance_m)
        want = heights[len(foot):len(foot) + m]
        want = np.resize(want, m) if want.size else np.resize(heights, m)
        seen = want + rng.normal(0.0, posture_m, m) if posture_m > 0 else want
        top = predict_head_px(px, seen, camera.K, camera.pose)
        ok &= _seen_whole(camera, px, top, min_height_px)
        take = np.flatnonzero(ok)[: n - len(foot)]
        foot = np.concatenate([foot, px[take]])
        head = np.concatenate([head, top[take]])
        kept_heights = np.concatenate([kept_heights, want[take]])
    if len(foot) < n:
        raise RuntimeError("camera sees too little ground for the walk")
    head = camera.distort(head) + rng.normal(0, noise_px, head.shape)
    foot = camera.distort(foot)
    foot = foot + rng.normal(0, noise_px, foot.shape)
    outlier = _spoil(rng, head, foot, outlier_share, camera.image_size)
    return Walk(head, foot, kept_heights, outlier)


def _spoil(rng: np.random.Generator, head: F64, foot: F64, share: float,
           image_size: tuple[int, int]) -> npt.NDArray[np.bool_]:
    """Replace a share of the rows, in place, by a detector's mistakes (a head 15–80 px
    off, a box cut to 55–85 % of the person, or a random pair); which rows."""
    w, h = image_size
    n = len(head)
    outlier = np.zeros(n, dtype=bool)
    bad = rng.choice(n, size=round(share * n), replace=False)
    outlier[bad] = True
    for i in bad.tolist():
        kind = rng.integers(3)
        if kind == 0:
            angle = rng.uniform(0, 2 * math.pi)
            head[i] += rng.uniform(15, 80) * np.array([math.cos(angle), math.sin(angle)])
        elif kind == 1:
            head[i] = foot[i] + rng.uniform(0.55, 0.85) * (head[i] - foot[i])
        else:
            foot[i] = [rng.uniform(0, w - 1), rng.uniform(h / 2, h - 1)]
            head[i] = foot[i] - [rng.uniform(-20, 20), rng.uniform(30, 300)]
    return outlier


def scene_edges(
    rng: np.random.Generator,
    camera: Camera,
    *,
    plumb: int = 4,
    ground: int = 3,
    noise_px: float = 0.7,
    points: int = 40,
    min_length_share: float = 0.10,
) -> list[F64]:
    """Straight edges of the camera's frame as an edge finder gives them: ``plumb`` vertical
    ones (building corners, poles, door frames: 2–6 m tall on the ground in view) and
    ``ground`` ones painted on the ground (5–15 m long), each a chain of ``points`` pixels
    through the lens with ``noise_px`` noise, inside the image and at least
    ``min_length_share`` of its diagonal long (as `app.calibration.lines` keeps them)."""
    w, h = camera.image_size
    min_length = min_length_share * math.hypot(w, h)
    t = np.linspace(0.0, 1.0, points)
    out: list[F64] = []
    for kind, count in (("plumb", plumb), ("ground", ground)):
        made = 0
        for _ in range(500 * max(count, 1)):
            if made >= count:
                break
            foot = np.array([[rng.uniform(0, w - 1), rng.uniform(h / 3, h - 1)]])
            ray, depth = _ground_rays(camera, foot)
            if not np.isfinite(depth[0]):
                continue
            if kind == "plumb":
                chain = predict_head_px(np.repeat(foot, points, axis=0),
                                        rng.uniform(2.0, 6.0) * t, camera.K, camera.pose)
            else:
                start = depth[0] * ray[0]
                # A direction along the ground: the camera's axes projected onto it.
                up = camera.pose.up
                angle = rng.uniform(0, math.pi)
                a = np.array([1.0, 0.0, 0.0]) - up * up[0]
                b = np.cross(up, a)
                along = math.cos(angle) * a / np.linalg.norm(a) + math.sin(angle) * b / (
                    np.linalg.norm(b))
                world = start + rng.uniform(5.0, 15.0) * t[:, None] * along
                if np.any(world[:, 2] <= 0.5):
                    continue
                projected = world @ camera.K.T
                chain = projected[:, :2] / projected[:, 2:3]
            if not (np.all((chain[:, 0] >= 0) & (chain[:, 0] <= w - 1) & (chain[:, 1] >= 0)
                           & (chain[:, 1] <= h - 1))
                    and np.linalg.norm(chain[-1] - chain[0]) >= min_length):
                continue
            out.append(camera.distort(chain) + rng.normal(0.0, noise_px, chain.shape))
            made += 1
    return out


def zigzag_walk(
    rng: np.random.Generator,
    camera: Camera,
    height_m: float,
    *,
    views: int = 40,
    legs: int = 3,
    noise_px: float = 1.5,
    posture_m: float = 0.0,
    outlier_share: float = 0.0,
    foot_rows: tuple[float, float] = (1.0 / 3.0, 1.0),
    side_share: float = 0.12,
    max_distance_m: float = 60.0,
) -> Walk:
    """A walk-through as the calibration guide asks for one: from near the camera to far,
    zig-zagging from one side of the view to the other, filmed, and ``views`` frames kept
    evenly along the path (`mohe calibrate auto` keeps one each time the foot moves, up to
    40 a track).

    The path joins ``legs`` + 1 turning points on the ground, straight on the ground between
    them: the first where the feet stand on the lowest row ``foot_rows`` allows (shares of
    the image height) with the whole person in view, the last on its highest (no farther
    than ``max_distance_m``), the rest
    evenly between in image rows, alternately ``side_share`` of the width from the left and
    from the right edge (a random side first). Frames where the person is not wholly in view
    are not kept, as the detector's box would touch the border. Noise, posture scatter and
    outliers as `visible_walk`.
    """
    w, h = camera.image_size

    def ground(px: F64) -> F64:
        rays, depth = _ground_rays(camera, px)
        if not np.isfinite(depth).all():
            raise RuntimeError("a turning point of the walk is above the horizon")
        return np.asarray(depth[:, None] * rays, dtype=np.float64)

    def whole(foot_px: F64) -> npt.NDArray[np.bool_]:
        top = predict_head_px(foot_px, np.full(len(foot_px), height_m), camera.K, camera.pose)
        return _seen_whole(camera, foot_px, top, 25.0)

    # The nearest row where a person near the side of the view is seen whole.
    rows = np.linspace(min(foot_rows[1] * h, h - 1), foot_rows[0] * h, 200)
    side = [side_share * (w - 1), (1.0 - side_share) * (w - 1)]
    seen = whole(np.column_stack([np.full(len(rows), side[0]), rows])) & whole(
        np.column_stack([np.full(len(rows), side[1]), rows]))
    if not seen.any():
        raise RuntimeError("camera sees too little ground for the walk")
    near_row = float(rows[np.argmax(seen)])
    # The farthest row within max_distance_m at both sides (nobody walks to the horizon).
    far_rows = np.linspace(foot_rows[0] * h, near_row, 200)
    near_enough = np.ones(len(far_rows), dtype=bool)
    for u in side:
        rays, depth = _ground_rays(camera, np.column_stack([np.full(len(far_rows), u),
                                                            far_rows]))
        near_enough &= depth * np.linalg.norm(rays, axis=1) <= max_distance_m
    far_row = float(far_rows[np.argmax(near_enough)]) if near_enough.any() else near_row
    if far_row >= near_row - 0.1 * h:
        raise RuntimeError("camera sees too little ground for the walk")
    turn_rows = np.linspace(near_row, far_row, legs + 1)
    first = int(rng.integers(2))
    turns_px = np.column_stack([[side[(first + k) % 2] for k in range(legs + 1)], turn_rows])
    turns = ground(turns_px)
    # Points on the ground, evenly spaced in path length.
    lengths = np.linalg.norm(np.diff(turns, axis=0), axis=1)
    at = np.concatenate([[0.0], np.cumsum(lengths)])
    s = np.linspace(0.0, at[-1], 10 * views)
    path = np.column_stack([np.interp(s, at, turns[:, k]) for k in range(3)])
    projected = path @ camera.K.T
    foot_px = projected[:, :2] / projected[:, 2:3]
    keep = np.flatnonzero(whole(foot_px))[:: 10]
    if len(keep) < 5:
        raise RuntimeError("camera sees too little of the walk")
    foot = foot_px[keep]
    n = len(foot)
    seen_h = height_m + (rng.normal(0.0, posture_m, n) if posture_m > 0 else np.zeros(n))
    head = predict_head_px(foot, seen_h, camera.K, camera.pose)
    head = camera.distort(head) + rng.normal(0, noise_px, head.shape)
    foot = camera.distort(foot) + rng.normal(0, noise_px, foot.shape)
    outlier = _spoil(rng, head, foot, outlier_share, camera.image_size)
    return Walk(head, foot, np.full(n, height_m), outlier)

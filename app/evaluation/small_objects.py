"""Small objects on the ground: real photographs cut out and stood on a rendered ground plane
at known distances, for ``mohe eval scene`` (the paper's Table 1 without the authors' frames).

The cut-outs are real photographs under free licences, never drawn shapes:

* ``sports ball``: the football at Messi's foot in OpenCV's ``messi5.jpg`` (Debian's
  ``opencv-doc`` sample data, Apache-2.0 / BSD-3-Clause; fetched by
  :mod:`app.evaluation.opencv_samples`), cut out along its circle;
* ``cup``: scikit-image's ``coffee`` photo (CC0, Rachel Michetti), the cup cut out along a
  hand-traced outline;
* ``bottle``: the plastic bottle standing on the table of the Kinect frame in OpenCV's
  surface-matching documentation (``gsoc_forg_matches.jpg``, opencv-doc, Apache-2.0 /
  BSD-3-Clause), cut out along a hand-traced outline (cap to foot);
* ``chair``: GCompris's public-domain photo of a white wooden chair (Pierre Gencey, Wikimedia
  Commons; Debian's ``gcompris-qt-data``, fetched by :mod:`app.evaluation.gcompris_photos`),
  cut out along a hand-traced outline of its frame, slats, seat and legs;
* ``person``: scikit-image's astronaut (public-domain NASA photo), the walker
  :func:`app.camera.scene.render_frame` stands in every scene.

Two cameras: ``carpark`` (:func:`carpark_profile`, 1.5 m up, pitched 4° down, no
distortion), rendered with :mod:`app.camera.scene`; and any profile with a free
homography and a lens, such as the shipped ``mohe-paper-01``, rendered through its own K, D
and H (:func:`render_through_homography`): ground and objects in undistorted pixels, heights
by the paper's model (the head ``f_y·h/z`` above the foot, ``z`` the foot's forward
distance), then distorted by D so the frame is what that camera records.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from app.camera.profile import CameraProfile
from app.camera.scene import render_frame
from app.core.types import F64, U8
from app.geometry.camera import apply_homography, distort_points, undistort_points

#: The football in messi5.jpg: centre (x, y) px and radius px.
_BALL_CIRCLE = (362.5, 312.0, 24.5)
#: The cup (rim, body and handle, without its saucer) in scikit-image's coffee photo.
_CUP_RIM = ((291, 112), (117, 95))  # ellipse centre, half-axes px
_CUP_BODY = ((178, 125), (405, 125), (372, 290), (300, 318), (226, 296))
_CUP_HANDLE = ((205, 228), (150, 236), (140, 292), (178, 322), (224, 300))
#: The bottle in gsoc_forg_matches.jpg (cap, shoulders, body to its foot on the table).
_BOTTLE_OUTLINE = ((748, 528), (756, 526), (761, 530), (761, 537), (766, 543), (768, 558),
                   (767, 580), (766, 600), (765, 626), (740, 627), (739, 612), (738, 588),
                   (738, 562), (739, 547), (744, 539), (748, 537))
#: The chair in GCompris's chair.webp (240×320): back frame, slats, seat, legs, rails.
_CHAIR_PARTS = (
    ((31, 26), (37, 45), (44, 70), (50, 100), (55, 130), (58, 160), (59, 190), (60, 220),
     (60, 250), (61, 263), (67, 263), (68, 250), (70, 220), (70, 190), (69, 160), (66, 130),
     (62, 100), (56, 70), (48, 45), (40, 30)),
    ((32, 24), (110, 38), (111, 46), (46, 38), (40, 30)),
    ((107, 40), (113, 40), (117, 70), (121, 100), (123, 120), (120, 126), (115, 120),
     (112, 100), (110, 70)),
    ((52, 64), (115, 62), (115, 70), (53, 72)),
    ((58, 80), (117, 76), (117, 83), (58, 88)),
    ((61, 95), (118, 89), (118, 96), (62, 102)),
    ((66, 138), (120, 122), (210, 127), (210, 135), (178, 150), (162, 150), (162, 167),
     (68, 162)),
    ((162, 147), (180, 148), (178, 200), (175, 250), (174, 288), (168, 289), (167, 250),
     (165, 200)),
    ((203, 130), (210, 128), (209, 180), (208, 238), (204, 238), (202, 180)),
    ((115, 160), (125, 160), (120, 220), (116, 220)),
    ((178, 150), (210, 133), (210, 150), (180, 168)),
    ((180, 185), (203, 170), (203, 177), (180, 193)),
)

#: The walker every scene has (the astronaut, 1.75 m, 8 m ahead).
WALKER_DISTANCE_M = 8.0
WALKER_HEIGHT_M = 1.75


@dataclass(frozen=True)
class Cutout:
    """A photographed object: BGR pixels, the object's mask (True on it) and its source."""

    label: str
    bgr: U8
    mask: npt.NDArray[np.bool_]
    source: str


@dataclass(frozen=True)
class Placed:
    """A cut-out standing on the ground ``distance_m`` ahead and ``lateral_m`` right,
    ``height_m`` tall."""

    cutout: Cutout
    distance_m: float
    lateral_m: float
    height_m: float


@dataclass(frozen=True)
class Truth:
    """One object of a rendered frame: its class, height and box (x1, y1, x2, y2 px);
    ``held``: in the walker's hand, so it must not be measured."""

    label: str
    height_m: float
    distance_m: float
    box: tuple[float, float, float, float]
    held: bool = False


def _tight(bgr: U8, mask: npt.NDArray[np.bool_], label: str, source: str) -> Cutout:
    ys, xs = np.nonzero(mask)
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    return Cutout(label, np.ascontiguousarray(bgr[y0:y1, x0:x1]), mask[y0:y1, x0:x1], source)


def _read(path: Path) -> U8:
    """The BGR photo at ``path``; FileNotFoundError when it cannot be read."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FileNotFoundError(f"{path}: cannot read the image")
    return np.asarray(image, np.uint8)


def _filled(shape: tuple[int, ...], polygons: Sequence[Sequence[tuple[int, int]]],
            mask: U8 | None = None) -> U8:
    """A (H, W) uint8 mask (``mask``, or a new one of ``shape``) with ``polygons`` filled."""
    out = np.zeros(shape[:2], np.uint8) if mask is None else mask
    for polygon in polygons:
        cv2.fillPoly(out, [np.array(polygon, np.int32)], 255)
    return out


def sports_ball(samples: Path) -> Cutout:
    """The football of OpenCV's messi5.jpg (``samples``: the opencv-doc data folder)."""
    image = _read(samples / "messi5.jpg")
    cx, cy, r = _BALL_CIRCLE
    mask = np.zeros(image.shape[:2], np.uint8)
    cv2.circle(mask, (round(cx), round(cy)), round(r), 255, -1)
    return _tight(image, mask > 0, "sports ball", "messi5.jpg (OpenCV samples, opencv-doc)")


def cup() -> Cutout:
    """The cup of scikit-image's coffee photo."""
    from skimage import data as skdata

    rgb = np.asarray(skdata.coffee(), np.uint8)  # type: ignore[no-untyped-call]
    bgr = np.ascontiguousarray(rgb[:, :, ::-1])
    mask = np.zeros(bgr.shape[:2], np.uint8)
    (ex, ey), (ax, ay) = _CUP_RIM
    cv2.ellipse(mask, (ex, ey), (ax, ay), 0.0, 0.0, 360.0, 255, -1)
    _filled(bgr.shape, (_CUP_BODY, _CUP_HANDLE), mask)
    return _tight(bgr, mask > 0, "cup", "coffee (scikit-image data)")


def bottle(samples: Path) -> Cutout:
    """The bottle of OpenCV's gsoc_forg_matches.jpg (``samples``: `opencv_samples.fetch`)."""
    image = _read(samples / "gsoc_forg_matches.jpg")
    return _tight(image, _filled(image.shape, (_BOTTLE_OUTLINE,)) > 0, "bottle",
                  "gsoc_forg_matches.jpg (OpenCV documentation, opencv-doc)")


def chair(photos: Path) -> Cutout:
    """The chair of GCompris's chair.webp (``photos``: `gcompris_photos.fetch`'s folder)."""
    image = _read(photos / "chair.webp")
    return _tight(image, _filled(image.shape, _CHAIR_PARTS) > 0, "chair",
                  "chair.webp (GCompris, gcompris-qt-data)")


def carpark_profile() -> CameraProfile:
    """A 1280×720 camera 1.5 m above a flat car park, pitched 4° down, no distortion."""
    return CameraProfile.model_validate({
        "id": "carpark",
        "image_size": [1280, 720],
        "intrinsics": {"fx": 1000.0, "fy": 1000.0, "cx": 640.0, "cy": 360.0},
        "distortion": {"model": "none", "coefficients": []},
        "ground": {"mount": {"height_m": 1.5, "pitch_deg": 4.0, "roll_deg": 0.0}},
    })


def _paste(frame: U8, cut: Cutout, foot_uv: F64, tall_px: float) -> tuple[
        float, float, float, float] | None:
    """Paste ``cut`` scaled to ``tall_px`` with its bottom-middle at ``foot_uv``; the
    object's box, or None when it does not fit in the frame."""
    tall = max(1, round(tall_px))
    wide = max(1, round(tall * cut.bgr.shape[1] / cut.bgr.shape[0]))
    left, top = round(float(foot_uv[0]) - wide / 2), round(float(foot_uv[1]) - tall)
    height, width = frame.shape[:2]
    if left < 0 or top < 0 or left + wide > width or top + tall > height:
        return None
    pixels = cv2.resize(cut.bgr, (wide, tall), interpolation=cv2.INTER_AREA)
    mask = cv2.resize(cut.mask.astype(np.uint8) * 255, (wide, tall),
                      interpolation=cv2.INTER_AREA) > 127
    region = frame[top : top + tall, left : left + wide]
    region[mask] = pixels[mask]
    return (float(left), float(top), float(left + wide), float(top + tall))


def render_on_mount(
    profile: CameraProfile, objects: Sequence[Placed], held: Sequence[Cutout] = (),
) -> tuple[U8, list[Truth]]:
    """A frame of a rigid-mount camera without distortion: the walker
    (:func:`app.camera.scene.render_frame`) and the ``objects``, farthest first; the
    ``held`` cut-outs (0.22 m) in the walker's hand, at hip height by the walker's side.
    Returns BGR (H, W, 3) uint8 and the truth of every object in view, the walker first."""
    geo = profile.geometry()
    if geo.pose is None:
        raise ValueError(f"camera {profile.id!r} has no rigid mount: use "
                         "render_through_homography")
    frame = render_frame(profile, distance_m=WALKER_DISTANCE_M, height_m=WALKER_HEIGHT_M)
    truths = [_walker_truth_on_mount(profile)]
    pose = geo.pose
    for obj in sorted(objects, key=lambda o: -o.distance_m):
        foot = pose.ground_to_camera(np.array([[obj.lateral_m, obj.distance_m]]))[0]
        points = np.stack([foot, foot + obj.height_m * pose.up]) @ geo.K.T
        uv = points[:, :2] / points[:, 2:]
        box = _paste(frame, obj.cutout, uv[0], float(uv[0, 1] - uv[1, 1]))
        if box is not None:
            truths.append(Truth(obj.cutout.label, obj.height_m, obj.distance_m, box))
    walker = truths[0].box
    tall = walker[3] - walker[1]
    for k, cut in enumerate(held):
        # In the hand: its bottom at 40 % of the walker's height, at the box's side.
        side = walker[2] - 0.1 * tall if k % 2 == 0 else walker[0] + 0.1 * tall
        hand = np.array([side, walker[3] - 0.4 * tall])
        box = _paste(frame, cut, hand, tall * 0.22 / WALKER_HEIGHT_M)
        if box is not None:
            truths.append(Truth(cut.label, 0.22, WALKER_DISTANCE_M, box, held=True))
    return frame, truths


def _walker_truth_on_mount(profile: CameraProfile) -> Truth:
    geo = profile.geometry()
    assert geo.pose is not None
    pose = geo.pose
    foot = pose.ground_to_camera(np.array([[0.0, WALKER_DISTANCE_M]]))[0]
    points = np.stack([foot, foot + WALKER_HEIGHT_M * pose.up]) @ geo.K.T
    (u, v), (_, head_v) = points[:, :2] / points[:, 2:]
    half = 0.5 * (v - head_v) * 350 / 493  # the astronaut cut-out's aspect
    return Truth("person", WALKER_HEIGHT_M, WALKER_DISTANCE_M,
                 (float(u - half), float(head_v), float(u + half), float(v)))


def _ground_texture() -> tuple[U8, F64]:
    """A noisy grey checkerboard, 2000 px over 80 m × 80 m, and its (3, 3) map from texture
    px to ground (x right, z forward) metres."""
    span_m, side_px = 80.0, 2000
    s = side_px / span_m
    rng = np.random.default_rng(7)
    board = (np.indices((40, 40)).sum(axis=0) % 2).astype(np.uint8) * 60 + 80
    tex = cv2.resize(board, (side_px, side_px), interpolation=cv2.INTER_NEAREST)
    tex = np.clip(tex + rng.normal(0, 12, tex.shape), 0, 255).astype(np.uint8)
    return (cv2.cvtColor(tex, cv2.COLOR_GRAY2BGR),
            np.array([[1 / s, 0, -span_m / 2], [0, -1 / s, span_m], [0, 0, 1]]))


def render_through_homography(
    profile: CameraProfile, objects: Sequence[Placed], *, walker_lateral_m: float = 0.0
) -> tuple[U8, list[Truth]]:
    """A frame of a camera with a free homography and its lens (K, D, H and A0 of the
    profile), as that camera records it: ground, the walker and the ``objects`` drawn in
    undistorted pixels with heights by the paper's model, then distorted by D. Returns BGR
    (H, W, 3) uint8 and the truth of every object in view (boxes in the recorded frame)."""
    from skimage import data as skdata

    geo = profile.geometry()
    width, height = geo.image_size
    a0 = geo.camera_position
    to_image: F64 = np.asarray(np.linalg.inv(geo.homography), np.float64)  # ground - A0 -> px
    tex, tex_to_ground = _ground_texture()
    shift = np.array([[1.0, 0, -a0[0]], [0, 1.0, -a0[1]], [0, 0, 1.0]])
    warp = to_image @ shift @ tex_to_ground
    flat = np.full((height, width, 3), (200, 170, 120), np.uint8)
    ground = cv2.warpPerspective(tex, warp, (width, height))
    inside = cv2.warpPerspective(np.full(tex.shape[:2], 255, np.uint8), warp, (width, height))
    horizon = _below_horizon(to_image, width, height)
    keep = (inside > 0) & horizon
    flat[keep] = ground[keep]
    rgb = np.asarray(skdata.astronaut(), np.uint8)  # type: ignore[no-untyped-call]
    astronaut = np.ascontiguousarray(rgb[14:507, 14:364, ::-1])
    walker = Cutout("person", astronaut, np.ones(astronaut.shape[:2], np.bool_), "astronaut")
    placed = [Placed(walker, WALKER_DISTANCE_M, walker_lateral_m, WALKER_HEIGHT_M),
              *objects]
    truths: list[Truth] = []
    fy = float(geo.K[1, 1])
    for obj in sorted(placed, key=lambda o: -o.distance_m):
        ground_xz = np.array([[obj.lateral_m, obj.distance_m]]) - a0
        foot = apply_homography(to_image, ground_xz)[0]
        foot_uv = foot[:2] / foot[2]
        box = _paste(flat, obj.cutout, foot_uv, fy * obj.height_m / obj.distance_m)
        if box is None:
            continue
        x1, y1, x2, y2 = box
        edge = np.array([[x1, y1], [x2, y1], [x1, y2], [x2, y2], [(x1 + x2) / 2, y1],
                         [(x1 + x2) / 2, y2]])
        raw = distort_points(edge, geo.K, geo.distortion_model, geo.distortion)
        truths.append(Truth(obj.cutout.label, obj.height_m, obj.distance_m,
                            (float(raw[:, 0].min()), float(raw[:, 1].min()),
                             float(raw[:, 0].max()), float(raw[:, 1].max()))))
    truths.sort(key=lambda t: t.label != "person")
    return _distort(flat, profile), truths


def _below_horizon(to_image: F64, width: int, height: int) -> npt.NDArray[np.bool_]:
    """(H, W) True where an undistorted pixel maps onto the ground ahead (w > 0 beyond
    the homography's horizon line is the sky)."""
    to_ground = np.linalg.inv(to_image)
    v, u = np.mgrid[0:height, 0:width]
    w = to_ground[2, 0] * u + to_ground[2, 1] * v + to_ground[2, 2]
    bottom = to_ground[2, 0] * (width / 2) + to_ground[2, 1] * (height - 1) + to_ground[2, 2]
    return np.asarray(np.sign(w) == np.sign(bottom), np.bool_)


def _distort(undistorted: U8, profile: CameraProfile) -> U8:
    """The frame the lens records: each recorded pixel samples the undistorted image where
    its undistorted position falls."""
    geo = profile.geometry()
    height, width = undistorted.shape[:2]
    v, u = np.mgrid[0:height, 0:width]
    raw = np.column_stack([u.ravel(), v.ravel()]).astype(np.float64)
    und = undistort_points(raw, geo.K, geo.distortion_model, geo.distortion)
    map_x = und[:, 0].reshape(height, width).astype(np.float32)
    map_y = und[:, 1].reshape(height, width).astype(np.float32)
    return np.asarray(cv2.remap(undistorted, map_x, map_y, cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_REPLICATE), np.uint8)


def paper_profile(repo: Path) -> CameraProfile:
    """The shipped ``mohe-paper-01`` camera (calibrations/mohe-paper-01.json)."""
    import json

    data = json.loads((repo / "calibrations" / "mohe-paper-01.json").read_text())
    return CameraProfile.model_validate({"id": "mohe-paper-01", **data})


#: The placements of every scene: balls and cups 5–15 m ahead, left and right; chairs
#: and bottles farther out to the side, clear of them and of each other.
_DISTANCES_M = (5.0, 7.5, 10.0, 12.5, 15.0)
_LATERALS_M = (-1.5, 1.5, -2.5, 2.5, -1.0)
_CHAIR_LATERALS_M = (2.4, -3.6, 4.2, -4.8, 3.6)
_BOTTLE_LATERALS_M = (-2.4, 3.0, -3.2, 3.6, -4.5)
BALL_HEIGHT_M = 0.22  # a size-5 football
CUP_HEIGHT_M = 0.2
CHAIR_HEIGHT_M = 0.4  # the chair of the paper's Table 1
BOTTLE_HEIGHT_M = 0.203  # the bottles of the paper's Table 1
#: What `mohe eval scene` asks the pipeline for, as an operator counting such objects would.
SCENE_CLASSES = ("person", "sports ball", "cup", "chair", "bottle")
#: IoU at which a measured box is the object of a truth box.
MATCH_IOU = 0.3


def scene_objects(samples: Path, photos: Path, *, mirror: bool = False) -> list[Placed]:
    """Balls, cups, chairs and bottles at 5, 7.5, 10, 12.5 and 15 m (``samples``: OpenCV's
    sample data, ``photos``: GCompris's); ``mirror`` swaps their sides."""
    ball, mug, seat, flask = sports_ball(samples), cup(), chair(photos), bottle(samples)
    sign = -1.0 if mirror else 1.0
    return [
        *(Placed(ball, d, sign * x, BALL_HEIGHT_M) for d, x in zip(_DISTANCES_M, _LATERALS_M,
                                                                   strict=True)),
        *(Placed(mug, d, -sign * x, CUP_HEIGHT_M) for d, x in zip(_DISTANCES_M, _LATERALS_M,
                                                                  strict=True)),
        *(Placed(seat, d, sign * x, CHAIR_HEIGHT_M) for d, x in zip(
            _DISTANCES_M, _CHAIR_LATERALS_M, strict=True)),
        *(Placed(flask, d, sign * x, BOTTLE_HEIGHT_M) for d, x in zip(
            _DISTANCES_M, _BOTTLE_LATERALS_M, strict=True)),
    ]


@dataclass(frozen=True)
class ClassScore:
    """One class over the rendered scenes: objects placed, measured (matched with the right
    label and a height), signed errors (measured − true, cm), false objects of that label,
    held objects that were measured, and the true heights (cm) of the measured ones."""

    label: str
    objects: int
    measured: int
    errors_cm: tuple[float, ...]
    false_objects: int
    held_measured: int
    true_cm: tuple[float, ...] = ()

    @property
    def recall(self) -> float:
        return self.measured / self.objects if self.objects else float("nan")

    @property
    def mae_cm(self) -> float:
        return float(np.mean(np.abs(self.errors_cm))) if self.errors_cm else float("nan")

    @property
    def mae_percent(self) -> float:
        """Mean absolute error as a percentage of each object's true height."""
        if not self.errors_cm or len(self.true_cm) != len(self.errors_cm):
            return float("nan")
        return float(np.mean(np.abs(self.errors_cm) / np.asarray(self.true_cm)) * 100.0)

    @property
    def bias_cm(self) -> float:
        return float(np.mean(self.errors_cm)) if self.errors_cm else float("nan")


def score_frame(
    truths: Sequence[Truth], labels: Sequence[str], boxes: F64, heights_m: F64
) -> dict[str, ClassScore]:
    """Match the measured objects (finite height) of one frame to its truths: the best IoU
    of the same label at MATCH_IOU or more, each truth once. A measured object matching no
    truth of its label is false; one over a held truth is a held object measured."""
    from app.detection.boxes import box_iou

    measured = np.flatnonzero(np.isfinite(heights_m))
    truth_boxes = np.array([t.box for t in truths], np.float64).reshape(-1, 4)
    iou = box_iou(boxes[measured], truth_boxes)
    taken = np.zeros(len(truths), np.bool_)
    found: dict[int, float] = {}
    false: dict[str, int] = {}
    held: dict[str, int] = {}
    for row in np.argsort(-heights_m[measured]).tolist():  # any order; stable for ties
        i = int(measured[row])
        same = np.array([t.label == labels[i] and not t.held for t in truths], np.bool_)
        over_held = np.array([t.held for t in truths], np.bool_) & (iou[row] >= MATCH_IOU)
        if over_held.any():
            key = truths[int(np.flatnonzero(over_held)[0])].label
            held[key] = held.get(key, 0) + 1
            continue
        ok = same & ~taken & (iou[row] >= MATCH_IOU)
        if ok.any():
            k = int(np.flatnonzero(ok)[np.argmax(iou[row][ok])])
            taken[k] = True
            found[k] = (float(heights_m[i]) - truths[k].height_m) * 100.0
        else:
            false[labels[i]] = false.get(labels[i], 0) + 1
    out: dict[str, ClassScore] = {}
    for name in dict.fromkeys([*(t.label for t in truths), *false]):
        ks = [k for k, t in enumerate(truths) if t.label == name and not t.held]
        out[name] = ClassScore(name, len(ks), sum(k in found for k in ks),
                               tuple(found[k] for k in ks if k in found),
                               false.get(name, 0), held.get(name, 0),
                               tuple(truths[k].height_m * 100.0 for k in ks if k in found))
    return out


def merge_scores(parts: Sequence[dict[str, ClassScore]]) -> dict[str, ClassScore]:
    """Per-class scores of several frames added up."""
    out: dict[str, ClassScore] = {}
    for part in parts:
        for name, s in part.items():
            o = out.get(name)
            out[name] = s if o is None else ClassScore(
                name, o.objects + s.objects, o.measured + s.measured, o.errors_cm + s.errors_cm,
                o.false_objects + s.false_objects, o.held_measured + s.held_measured,
                o.true_cm + s.true_cm)
    return out


def format_scores(scores: dict[str, ClassScore], title: str) -> str:
    """A table per class: objects, measured, recall, MAE (cm and % of height), bias cm,
    false objects, held measured."""
    lines = [title, f"{'class':<12} {'objects':>7} {'measured':>8} {'recall':>7} "
                    f"{'MAE cm':>7} {'MAE %':>6} {'bias cm':>7} {'false':>6} "
                    f"{'held measured':>13}"]
    for s in scores.values():
        recall = "-" if not s.objects else f"{100 * s.recall:.0f}%"
        mae = "-" if not s.errors_cm else f"{s.mae_cm:.1f}"
        pct = "-" if not np.isfinite(s.mae_percent) else f"{s.mae_percent:.1f}"
        bias = "-" if not s.errors_cm else f"{s.bias_cm:+.1f}"
        lines.append(f"{s.label:<12} {s.objects:>7} {s.measured:>8} {recall:>7} {mae:>7} "
                     f"{pct:>6} {bias:>7} {s.false_objects:>6} {s.held_measured:>13}")
    return "\n".join(lines)


def render_scenes(
    samples: Path, repo: Path, photos: Path
) -> list[tuple[CameraProfile, U8, list[Truth]]]:
    """The frames ``mohe eval scene`` measures: the car-park camera with the objects on
    either side and a ball in the walker's hand, and ``mohe-paper-01`` through its own K, D
    and H (the walker 1 m left, so the ball 15 m ahead is not behind the walker's legs)."""
    carpark = carpark_profile()
    ball = sports_ball(samples)
    frames: list[tuple[CameraProfile, U8, list[Truth]]] = []
    for mirror in (False, True):
        frame, truths = render_on_mount(carpark, scene_objects(samples, photos, mirror=mirror),
                                        held=(ball,))
        frames.append((carpark, frame, truths))
    paper = paper_profile(repo)
    for mirror in (False, True):
        frame, truths = render_through_homography(
            paper, scene_objects(samples, photos, mirror=mirror), walker_lateral_m=-0.6)
        frames.append((paper, frame, truths))
    return frames

"""Plausible heights: a measured height outside its class's range is junk, not a measurement.

A COCO detector at c0 = 0.25 calls a traffic cone a "person" and a shop front a "train";
the geometry then measures them exactly, as a 0.2 m person or a 2.9 m train. Such objects
are still reported (with ``reason: "implausible_height"`` and their raw value) but they
carry no height, so tracks, metrics and counts never see them.

Three checks, vectorised over the N boxes of a frame:

* **size** — a box shorter than ``min_box_height_px`` (the profile's) is ``box_too_small``:
  at 10 px one pixel of box jitter is already 10 % of the height;
* **range** — a finite height more than ``RANGE_SIGMAS`` of its own ``height_sigma_m``
  (pixel noise) outside its class's ``[low, high]`` metres is ``implausible_height``. The
  ground model's error is deliberately not in that slack: it grows with distance (h·z·δθ/H,
  see :mod:`app.tracking.tracker`) and would let every far box through (measured: on the
  KITTI object split it raised false measured objects from 3.2 to 3.9 per frame). On a
  camera whose ground is off, true objects then read implausible: the range exposes the
  calibration instead of hiding it (KITTI tracking 0001 with the mean plane: cars 30 %
  short on the left, see the README). Where the profile says the ground is not the plane
  (``ground_sigma_m``), that σ is in the slack: it is part of the height's own σ. A class
  whose range is None never stands on the ground with the bottom of its box (a traffic
  light, a kite, a tie): the foot point is not a ground contact, so no height from it is
  plausible, unless the request names that class (:meth:`PlausibilityRules.measuring`:
  then it is measured unchecked). A class absent from the table (a custom model's own
  class) is not checked;
* **duplicates** — a box lying at least ``PART_OVERLAP`` inside, or overlapping at IoU
  ``DUPLICATE_IOU`` or more, a more confident box of the same class group (``CLASS_GROUPS``)
  that passed the first two checks is ``duplicate``: a detector run on tiles or at low c0
  also finds a walker's torso or a car's rear as objects of their own, and calls one van
  both "car" and "truck", or a far truck both "bus" and "train" (its NMS is per class).

Default ranges are typical real-world heights as the box shows them for an object standing
on the ground, wide enough for the spread of the class: adult stature (NCD-RisC 2016) and
children from about 3 years for people; passenger cars (EU M1, 1.2–2.0 m) plus SUVs; COCO's
"truck" includes pickups and vans (1.6 m) up to the EU 4 m limit plus loads; buses up to
double-deckers (4.4 m); bicycles with saddle and bars 0.7–1.5 m. Objects people set down
stand on the ground too and are measured there (bottles 0.1–0.6 m, balls 0.05–0.4 m, cups,
bags, suitcases, low chairs from 0.35 m): held by a person they are ``held`` instead.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from app.core.types import F64, Mask

if TYPE_CHECKING:
    from app.camera.profile import CameraProfile
    from app.geometry.camera import CameraGeometry
    from app.geometry.henet import HeightEstimates
    from app.pipeline.objects import Objects


IMPLAUSIBLE_HEIGHT = "implausible_height"
BOX_TOO_SMALL = "box_too_small"
DUPLICATE = "duplicate"
HELD = "held"
REASONS: tuple[str, ...] = (BOX_TOO_SMALL, IMPLAUSIBLE_HEIGHT, DUPLICATE, HELD)
DEFAULT_MIN_BOX_HEIGHT_PX = 10.0
RANGE_SIGMAS = 2.0
# Share of a box's area inside a more confident box of its class that makes it a part of
# that object. A person behind another is rarely covered this much and still detected.
PART_OVERLAP = 0.9
DUPLICATE_IOU = 0.7
#: Classes one object is called interchangeably; a class absent here is its own group.
CLASS_GROUPS: Mapping[str, str] = {
    "truck": "car", "bus": "car", "train": "car", "motorcycle": "bicycle", "couch": "chair",
    "bench": "chair",
}

#: Classes a person carries: measurable where they stand on the ground, ``held`` where a
#: person's box holds them (their foot is then a hand, a hip or a back, not the ground).
HOLDABLE: frozenset[str] = frozenset({
    "bottle", "cup", "sports ball", "backpack", "handbag", "suitcase", "umbrella",
    "wine glass", "frisbee", "teddy bear", "cell phone", "book",
})
#: The class whose boxes hold the HOLDABLE ones.
HOLDER = "person"
#: Share of a box's area inside a person's box from which a foot above the person's foot
#: makes it held: a bottle in a hand lies wholly inside, a handbag at the side sticks out.
HELD_TOUCH = 0.25
#: How far (a share of the person's box height) above the person's foot row a foot may lie
#: and still stand on the ground beside the person: an object 1 m behind a walker 10 m
#: from a car's camera sits about 8 % of the walker's height higher in the image.
GROUND_TOLERANCE = 0.1

Range = tuple[float, float] | None

#: Plausible heights in metres of every COCO-80 class (None: never measurable from its box).
DEFAULT_HEIGHT_RANGES_M: Mapping[str, Range] = {
    "person": (0.9, 2.3), "bicycle": (0.7, 1.5), "car": (1.2, 2.2), "motorcycle": (0.8, 1.6),
    "airplane": (2.0, 25.0), "bus": (2.5, 4.5), "train": (3.0, 5.0), "truck": (1.6, 4.5),
    "boat": (0.3, 15.0), "traffic light": None, "fire hydrant": (0.4, 1.1),
    "stop sign": None, "parking meter": None, "bench": (0.4, 1.2), "bird": None,
    "cat": (0.15, 0.5), "dog": (0.2, 1.1), "horse": (1.0, 2.5), "sheep": (0.5, 1.3),
    "cow": (1.0, 2.0), "elephant": (1.8, 4.0), "bear": (0.6, 3.0), "zebra": (1.0, 1.8),
    "giraffe": (2.5, 6.0), "backpack": (0.25, 0.7), "umbrella": None, "handbag": (0.15, 0.5),
    "tie": None,
    "suitcase": (0.3, 1.0), "frisbee": None, "skis": None, "snowboard": None,
    "sports ball": (0.05, 0.4), "kite": None, "baseball bat": None, "baseball glove": None,
    "skateboard": None, "surfboard": None, "tennis racket": None, "bottle": (0.1, 0.6),
    "wine glass": None, "cup": (0.06, 0.25), "fork": None, "knife": None, "spoon": None,
    "bowl": None,
    "banana": None, "apple": None, "sandwich": None, "orange": None, "broccoli": None,
    "carrot": None, "hot dog": None, "pizza": None, "donut": None, "cake": None,
    "chair": (0.35, 1.3), "couch": (0.6, 1.2), "potted plant": (0.15, 2.5), "bed": (0.3, 1.4),
    "dining table": (0.6, 1.2), "toilet": (0.6, 1.0), "tv": None, "laptop": None,
    "mouse": None, "remote": None, "keyboard": None, "cell phone": None, "microwave": None,
    "oven": None, "toaster": None, "sink": None, "refrigerator": (1.4, 2.1), "book": None,
    "clock": None, "vase": None, "scissors": None, "teddy bear": None, "hair drier": None,
    "toothbrush": None,
}


@dataclass(frozen=True)
class PlausibilityRules:
    """Height ranges by class name (metres) and the least box height in pixels.

    ranges_m: class name -> (low, high) metres, or None for "never plausible"; names absent
        are not checked. min_box_height_px: boxes shorter than this are too small to measure.
    ground_sigma_m: σ of the ground's height off the camera's plane 10 m ahead, m (0: the
        ground is the plane); it adds to each height's σ (:func:`with_ground_sigma`), so a
        person on a street rising away reads tall with a σ that says why, not implausible.
    """

    ranges_m: Mapping[str, Range] = field(default_factory=lambda: dict(DEFAULT_HEIGHT_RANGES_M))
    min_box_height_px: float = DEFAULT_MIN_BOX_HEIGHT_PX
    ground_sigma_m: float = 0.0
    #: bounds_for by class-name list: a model's 80 names are looked up once, not per frame.
    _bounds: dict[tuple[str, ...], tuple[F64, F64]] = field(
        default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.min_box_height_px) and self.min_box_height_px >= 0.0):
            raise ValueError(
                f"min_box_height_px must be a finite number >= 0, got {self.min_box_height_px}"
            )
        if not (np.isfinite(self.ground_sigma_m) and self.ground_sigma_m >= 0.0):
            raise ValueError(
                f"ground_sigma_m must be a finite number >= 0, got {self.ground_sigma_m}"
            )
        for name, bounds in self.ranges_m.items():
            if bounds is not None and not (0.0 <= bounds[0] < bounds[1] < np.inf):
                raise ValueError(
                    f"height range of {name!r} must be [low, high] metres with "
                    f"0 <= low < high, got {list(bounds)}"
                )

    def with_overrides(
        self, ranges_m: Mapping[str, Range] | None = None, min_box_height_px: float | None = None,
        ground_sigma_m: float | None = None,
    ) -> PlausibilityRules:
        """These rules with some classes' ranges (or the box size, or the ground's σ)
        replaced."""
        return PlausibilityRules(
            ranges_m={**self.ranges_m, **(ranges_m or {})},
            min_box_height_px=(
                self.min_box_height_px if min_box_height_px is None else min_box_height_px
            ),
            ground_sigma_m=self.ground_sigma_m if ground_sigma_m is None else ground_sigma_m,
        )

    def bounds_for(self, class_names: Sequence[str]) -> tuple[F64, F64]:
        """(C,) low and (C,) high metres for a model's C class names: unchecked classes get
        [0, inf], never-plausible ones [inf, -inf] (nothing lies inside)."""
        key = tuple(class_names)
        cached = self._bounds.get(key)
        if cached is None:
            cached = self._bounds_of(key)
            cached[0].setflags(write=False)
            cached[1].setflags(write=False)
            self._bounds[key] = cached
        return cached

    def _bounds_of(self, class_names: Sequence[str]) -> tuple[F64, F64]:
        low = np.zeros(len(class_names))
        high = np.full(len(class_names), np.inf)
        for i, name in enumerate(class_names):
            if name not in self.ranges_m:
                continue
            bounds = self.ranges_m[name]
            low[i], high[i] = (np.inf, -np.inf) if bounds is None else bounds
        return low, high


    def measuring(self, named: Sequence[str] | None) -> PlausibilityRules:
        """These rules for a request that names ``named`` classes: a named class is never
        unmeasurable, so one whose range is None is measured without a range check."""
        never = [name for name in named or () if name in self.ranges_m
                 and self.ranges_m[name] is None]
        if not never:
            return self
        return PlausibilityRules(
            ranges_m={k: v for k, v in self.ranges_m.items() if k not in never},
            min_box_height_px=self.min_box_height_px, ground_sigma_m=self.ground_sigma_m,
        )


DEFAULT_RULES = PlausibilityRules()


def rules_for(
    profile: CameraProfile, named: Sequence[str] | None = None
) -> PlausibilityRules:
    """The camera's rules: the defaults with the profile's overrides, for a request naming
    the ``named`` classes (None: the profile's classes, if any)."""
    options = profile.plausibility
    rules = (DEFAULT_RULES if options is None
             else DEFAULT_RULES.with_overrides(options.heights_m, options.min_box_height_px,
                                               options.ground_sigma_m))
    return rules.measuring(profile.classes if named is None else named)


def with_ground_sigma(
    heights: HeightEstimates, geometry: CameraGeometry, rules: PlausibilityRules
) -> HeightEstimates:
    """The heights with the σ of the ground's unknown offset off the plane
    (:func:`app.geometry.off_plane.off_plane_height_sigma`, ``rules.ground_sigma_m``) added
    in squares to ``height_sigma_m``; unchanged where the ground is the plane."""
    if rules.ground_sigma_m == 0.0 or len(heights.height_m) == 0:
        return heights
    from dataclasses import replace

    from app.geometry.off_plane import off_plane_height_sigma

    ground = off_plane_height_sigma(heights.height_m, heights.distance_m, geometry,
                                    rules.ground_sigma_m)
    return replace(heights, height_sigma_m=np.hypot(heights.height_sigma_m,
                                                     np.nan_to_num(ground)))


def implausible_reasons(
    box_xyxy: npt.ArrayLike,
    class_id: npt.ArrayLike,
    class_names: Sequence[str],
    height_m: npt.ArrayLike,
    rules: PlausibilityRules = DEFAULT_RULES,
    confidence: npt.ArrayLike | None = None,
    height_sigma_m: npt.ArrayLike | None = None,
) -> npt.NDArray[np.object_]:
    """(N,) object array: ``box_too_small``, ``implausible_height``, ``held``,
    ``duplicate`` or None per box.

    box_xyxy: (N, 4) px; class_id: (N,) indices into ``class_names``; height_m: (N,) metres,
    NaN where the geometry could not measure (None here: their geometric reason stands,
    except for a class that is never plausible); confidence: (N,) scores for the duplicates
    check (None: no duplicates check); height_sigma_m: (N,) standard deviations in metres
    that widen each range by RANGE_SIGMAS of them (None: 0). The size check comes first,
    then the range, then ``held`` (see :func:`held_by_a_person`), duplicates last.
    """
    boxes = np.asarray(box_xyxy, dtype=np.float64).reshape(-1, 4)
    ids = np.asarray(class_id, dtype=np.int64).reshape(-1)
    heights = np.asarray(height_m, dtype=np.float64).reshape(-1)
    if not (ids.shape[0] == heights.shape[0] == boxes.shape[0]):
        raise ValueError(
            f"need one class id and height per box: {boxes.shape[0]} boxes, "
            f"{ids.shape[0]} class ids, {heights.shape[0]} heights"
        )
    low, high = rules.bounds_for(class_names)
    finite = np.isfinite(heights)
    small = finite & ((boxes[:, 3] - boxes[:, 1]) < rules.min_box_height_px)
    never = low[ids] > high[ids]
    slack = RANGE_SIGMAS * (
        np.zeros_like(heights) if height_sigma_m is None
        else np.nan_to_num(np.asarray(height_sigma_m, np.float64).reshape(-1))
    )
    inside = (heights + slack >= low[ids]) & (heights - slack <= high[ids])
    outside = (finite & ~inside) | never
    reasons = np.full(boxes.shape[0], None, dtype=object)
    reasons[outside] = IMPLAUSIBLE_HEIGHT
    reasons[small & ~never] = BOX_TOO_SMALL
    # Only a person of plausible height holds things: a 0.2 m "person" is a cup.
    held = held_by_a_person(boxes, ids, class_names, holders=~outside & ~small) & ~small
    reasons[held] = HELD
    outside |= held
    if confidence is not None:
        group_of = {name: i for i, name in enumerate(dict.fromkeys(
            CLASS_GROUPS.get(c, c) for c in class_names))}
        groups = np.array([group_of[CLASS_GROUPS.get(c, c)] for c in class_names], np.int64)
        ok = finite & ~outside & ~small
        dup = duplicates(boxes, groups[ids] if ids.size else ids,
                         np.asarray(confidence, np.float64).reshape(-1), ok)
        reasons[dup] = DUPLICATE
    return reasons


def held_by_a_person(
    box_xyxy: F64, class_id: npt.NDArray[np.int64], class_names: Sequence[str],
    holders: Mask | None = None,
) -> Mask:
    """(N,) True for a box of a HOLDABLE class that a person's box of the same frame holds:
    at least HELD_TOUCH of its area inside that box and its foot (bottom edge) more than
    GROUND_TOLERANCE of the person's box height above the person's foot row, so not on the
    ground where the person stands (a bottle at a walker's feet, wholly inside the walker's
    box, stays measurable; one in the hand does not).

    box_xyxy (N, 4) px, class_id (N,) into ``class_names``; holders: (N,) the boxes that
    may hold (None: every person's).
    """
    from app.detection.boxes import box_area, box_intersection

    holdable_class, holder_class = _holding_classes(tuple(class_names))
    known = class_id < len(holdable_class)
    safe = np.where(known, class_id, 0)
    holdable = known & holdable_class[safe]
    person = known & holder_class[safe]
    if holders is not None:
        person &= holders
    if not (holdable.any() and person.any()):
        return np.zeros(box_xyxy.shape[0], np.bool_)
    held_boxes, people = box_xyxy[holdable], box_xyxy[person]
    share = box_intersection(held_boxes, people) / np.maximum(box_area(held_boxes), 1e-9)[:, None]
    person_h = people[:, 3] - people[:, 1]
    raised = held_boxes[:, 3, None] < people[None, :, 3] - GROUND_TOLERANCE * person_h[None, :]
    hit = (share >= HELD_TOUCH) & raised
    out = np.zeros(box_xyxy.shape[0], np.bool_)
    out[holdable] = hit.any(axis=1)
    return out


@lru_cache(maxsize=16)
def _holding_classes(class_names: tuple[str, ...]) -> tuple[Mask, Mask]:
    """(C,) HOLDABLE and (C,) HOLDER flags of a model's class names."""
    return (np.array([c in HOLDABLE for c in class_names], np.bool_),
            np.array([c == HOLDER for c in class_names], np.bool_))


def duplicates(
    box_xyxy: F64, group: npt.NDArray[np.int64], confidence: F64, candidate: Mask
) -> Mask:
    """(N,) True where a ``candidate`` box lies at least PART_OVERLAP inside, or overlaps at
    IoU >= DUPLICATE_IOU, a more confident candidate box of the same group; of two equally
    confident ones the earlier box stands (one object found twice is measured once).

    box_xyxy (N, 4) px; group, confidence, candidate (N,).
    """
    from app.detection.boxes import box_area, box_intersection

    inter = box_intersection(box_xyxy, box_xyxy)
    area = box_area(box_xyxy)
    inside = inter / np.maximum(area, 1e-9)[:, None]
    iou = inter / np.maximum(area[:, None] + area[None, :] - inter, 1e-9)
    order = np.arange(box_xyxy.shape[0])
    stronger = (confidence[None, :] > confidence[:, None]) | (
        (confidence[None, :] == confidence[:, None]) & (order[None, :] < order[:, None]))
    covers = (
        ((inside >= PART_OVERLAP) | (iou >= DUPLICATE_IOU))
        & (group[:, None] == group[None, :])
        & stronger
        & candidate[None, :]
    )
    return np.asarray(candidate & covers.any(axis=1), np.bool_)


def screen(objects: Objects, rules: PlausibilityRules = DEFAULT_RULES) -> Objects:
    """The objects with implausible heights (see :func:`implausible_reasons`) set to NaN
    and their reason recorded; everything else, foot and head included, is unchanged."""
    reasons = implausible_reasons(
        objects.xyxy, objects.class_id, objects.class_names, objects.height_m, rules,
        confidence=objects.confidence, height_sigma_m=objects.height_sigma_m,
    )
    flagged = reasons != None  # noqa: E711 (element-wise on an object array)
    return objects.where(flagged, height_m=np.nan, height_sigma_m=np.nan, reason=reasons)

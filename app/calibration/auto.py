"""Head/foot observations from a video or frames, with the project's detector and tracker.

Every frame is run through the detector; boxes of the wanted classes are tracked
(`HeightTracker` association, so one person keeps one label) and a box becomes an
observation (head = top middle, foot = bottom middle) only when it is

* confident: ``confidence >= min_confidence`` (0.5 by default, above the service's c0);
* whole: at least ``edge_margin_px`` from every image border (a cut box has no foot or head);
* upright: for people, at least ``min_person_aspect`` times taller than wide (sitting,
  bending and merged boxes are wider);
* big enough: ``min_height_px`` tall, where a box edge's pixel is a small share of it.

A track adds an observation only after its foot has moved ``min_move`` of the image
diagonal since its last one, and at most ``max_per_track`` of them, so that a person
standing still is one observation rather than hundreds; each observation then weighs
n^(-1/4) for a track of n, so a long walk counts for more than a glimpse but not n times
more.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from app.detection.types import Detections
from app.tracking.tracker import HeightTracker

if TYPE_CHECKING:
    from app.pipeline.estimate import DetectorLike

F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]


@dataclass(frozen=True)
class AutoOptions:
    """Which boxes become observations (module docstring)."""

    classes: tuple[str, ...] = ("person",)
    min_confidence: float = 0.5
    edge_margin_px: float = 4.0
    min_height_px: float = 30.0
    min_person_aspect: float = 1.8
    min_move: float = 0.01
    max_per_track: int = 40


@dataclass
class Collected:
    """The observations kept: head_px, foot_px (N, 2) raw pixels; label (N,) the class;
    track (N,) "class:id"; frame (N,) index of the frame; weight (N,).
    frames: frames read; boxes: boxes of the wanted classes seen; image_size (w, h)."""

    head_px: F64
    foot_px: F64
    label: list[str]
    track: list[str]
    frame: list[int]
    weight: F64
    frames: int
    boxes: int
    image_size: tuple[int, int] | None
    example: U8 | None = field(default=None, repr=False)


def select_boxes(
    det: Detections, size: tuple[int, int], options: AutoOptions
) -> npt.NDArray[np.bool_]:
    """(N,) which boxes qualify as observations (confident, whole, upright, big enough)."""
    w, h = size
    x1, y1, x2, y2 = (det.xyxy[:, i].astype(np.float64) for i in range(4))
    m = options.edge_margin_px
    labels = np.array(det.labels, dtype=object)
    wanted = np.isin(labels, list(options.classes))
    whole = (x1 >= m) & (y1 >= m) & (x2 <= w - 1 - m) & (y2 <= h - 1 - m)
    tall = (y2 - y1) >= options.min_height_px
    aspect = (y2 - y1) / np.maximum(x2 - x1, 1e-6)
    upright = np.where(labels == "person", aspect >= options.min_person_aspect, True)
    confident = det.confidence >= options.min_confidence
    return np.asarray(wanted & whole & tall & upright & confident, dtype=np.bool_)


def collect_observations(
    frames: Iterable[tuple[str, U8]],
    detector: DetectorLike,
    options: AutoOptions | None = None,
    *,
    input_mode: str | None = None,
    on_frame: Callable[[], object] | None = None,
) -> Collected:
    """Run the detector over BGR frames (H, W, 3) and keep the observations.

    on_frame: called once per frame (a progress bar's update), or None.
    """
    options = options or AutoOptions()
    tracker = HeightTracker(class_groups={})
    heads: list[F64] = []
    feet: list[F64] = []
    labels: list[str] = []
    tracks: list[str] = []
    frame_index: list[int] = []
    last_foot: dict[str, F64] = {}
    kept: dict[str, int] = {}
    size: tuple[int, int] | None = None
    example: U8 | None = None
    boxes = 0
    count = 0
    for i, (name, image) in enumerate(frames):
        h, w = image.shape[:2]
        if size is None:
            size = (w, h)
        elif size != (w, h):
            raise ValueError(f"{name}: {w}x{h}, but earlier frames are {size[0]}x{size[1]}")
        output = detector.detect(image, input_mode=input_mode,
                                 conf=min(0.3, options.min_confidence))
        det: Detections = output.detections
        wanted = np.isin(np.array(det.labels, dtype=object), list(options.classes))
        det = det[wanted]
        boxes += len(det)
        n = len(det)
        ids, _ = tracker.step(det.xyxy, det.labels, np.full(n, np.nan), np.zeros(n, bool))
        good = select_boxes(det, size, options)
        diagonal = math.hypot(w, h)
        for j in np.flatnonzero(good).tolist():
            x1, y1, x2, y2 = det.xyxy[j].astype(np.float64)
            key = f"{det.labels[j]}:{int(ids[j])}"
            foot = np.array([0.5 * (x1 + x2), y2])
            prev = last_foot.get(key)
            if prev is not None and np.linalg.norm(foot - prev) < options.min_move * diagonal:
                continue
            if kept.get(key, 0) >= options.max_per_track:
                continue
            last_foot[key] = foot
            kept[key] = kept.get(key, 0) + 1
            heads.append(np.array([0.5 * (x1 + x2), y1]))
            feet.append(foot)
            labels.append(det.labels[j])
            tracks.append(key)
            frame_index.append(i)
        if example is None or (good.any() and i % 10 == 0):
            example = image
        count += 1
        if on_frame is not None:
            on_frame()
    weight = np.array([kept[t] ** -0.25 for t in tracks], dtype=np.float64)
    return Collected(
        head_px=np.array(heads).reshape(-1, 2), foot_px=np.array(feet).reshape(-1, 2),
        label=labels, track=tracks, frame=frame_index, weight=weight, frames=count,
        boxes=boxes, image_size=size, example=example,
    )

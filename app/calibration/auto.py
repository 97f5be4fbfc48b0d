"""Head/foot observations from detected boxes: one collector for ``mohe calibrate auto`` and
for a running camera's calibration session, so that the same frames give the same answer.

Boxes of the wanted classes are tracked (`HeightTracker` association, so one person keeps
one label) and a box becomes an observation (head = top middle, foot = bottom middle) only
when it is

* confident: ``confidence >= min_confidence`` (0.5 by default, above the service's c0);
* whole: at least ``edge_margin_px`` from every image border (a cut box has no foot or head);
* big enough: ``min_height_px`` tall, where a box edge's pixel is a small share of it;
* moving: its foot has moved ``min_move`` of the image diagonal since its track's last
  observation, so that a person standing still is one observation rather than hundreds;
* upright: for people, a height/width of at least ``aspect_share`` (80 %) of the median
  height/width of its own track's boxes, and at least 1 (sitting, bending and merged boxes
  are wider than the same walker upright; how wide a walker is depends on the camera and
  the person, so the bar is the walker's own shape). ``min_person_aspect`` sets a fixed bar
  instead;
* one of the first ``max_per_track`` upright observations of its track.

Each observation then weighs n^(-1/4) for a track of n, so a long walk counts for more than
a glimpse but not n times more. When too few boxes are kept, the refusal counts what each
filter dropped and names the option that changes the one that dropped most.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import numpy.typing as npt

from app.calibration.errors import CalibrationError
from app.calibration.walk import MIN_OBSERVATIONS, PRIORS, HeightPrior, WalkFit, fit_walk
from app.core.types import F64, U8
from app.detection.types import Detections
from app.tracking.tracker import HeightTracker

if TYPE_CHECKING:
    from app.camera.profile import CameraProfile
    from app.geometry.camera import DistortionModel
    from app.pipeline.estimate import DetectorLike

Style = Literal["cli", "api"]

#: A person box wider than tall is never an upright walker, whatever the walker's median.
ASPECT_FLOOR = 1.0
#: Candidate boxes kept per track before the upright filter (a multiple of max_per_track),
#: and in all: what a session holds at most.
_CANDIDATES_PER_TRACK = 4
MAX_CANDIDATES = 20000
#: The filters in the order a box meets them, with what each checks.
FILTERS = ("confidence", "whole", "small", "still", "upright", "per_track")


@dataclass(frozen=True)
class AutoOptions:
    """Which boxes become observations (module docstring). min_person_aspect: a fixed
    least height/width of a person box, or None for the walker's own (``aspect_share`` of
    its track's median, at least ``ASPECT_FLOOR``)."""

    classes: tuple[str, ...] = ("person",)
    min_confidence: float = 0.5
    edge_margin_px: float = 4.0
    min_height_px: float = 30.0
    min_person_aspect: float | None = None
    aspect_share: float = 0.8
    min_move: float = 0.01
    max_per_track: int = 40

    def upright_rule(self) -> str:
        """The upright filter in words."""
        if self.min_person_aspect is not None:
            return f"height/width at least {self.min_person_aspect:g}"
        return (f"height/width at least {100 * self.aspect_share:.0f} % of the walker's median "
                f"and at least {ASPECT_FLOOR:g}")


@dataclass
class Collected:
    """The observations kept: head_px, foot_px (N, 2) raw pixels of the camera's image;
    label (N,) the class; track (N,) "class:id"; frame (N,) index of the frame; weight (N,).
    frames: frames read; boxes: boxes of the wanted classes seen; image_size (w, h);
    dropped: boxes each filter (``FILTERS``) dropped; aspect_median: the median
    height/width of the person boxes the upright filter judged (None: none)."""

    head_px: F64
    foot_px: F64
    label: list[str]
    track: list[str]
    frame: list[int]
    weight: F64
    frames: int
    boxes: int
    image_size: tuple[int, int] | None
    dropped: dict[str, int] = field(default_factory=dict)
    aspect_median: float | None = None
    example: U8 | None = field(default=None, repr=False)

    def summary(self, classes: Iterable[str]) -> str:
        """One line: frames, boxes, observations, tracks."""
        n_tracks = len(set(self.track))
        return (f"{self.frames} frames, {self.boxes} {'/'.join(classes)} boxes, "
                f"{len(self.track)} observations kept from {n_tracks} track"
                f"{'s' if n_tracks != 1 else ''} (confident, whole, upright, moving)")


class ObservationCollector:
    """Observations from one camera's frames, fed one frame's detections at a time.

    image_size: the camera's image (w, h); boxes of frames of another size are mapped to
    it (pixel centres kept, as cv2.resize does). None: the first frame's size. Not
    thread-safe: a caller feeding it from several threads holds a lock.
    """

    def __init__(self, options: AutoOptions | None = None,
                 image_size: tuple[int, int] | None = None) -> None:
        self.options = options or AutoOptions()
        self.image_size = image_size
        self.frames = 0
        self.boxes = 0
        self.example: U8 | None = None
        self._tracker = HeightTracker(class_groups={})
        self._head: list[tuple[float, float]] = []
        self._foot: list[tuple[float, float]] = []
        self._aspect: list[float] = []
        self._track: list[str] = []
        self._label: list[str] = []
        self._frame: list[int] = []
        self._last_foot: dict[str, tuple[float, float]] = {}
        self._per_track: dict[str, int] = {}
        self._dropped = dict.fromkeys(FILTERS, 0)

    @property
    def candidates(self) -> int:
        """Boxes kept so far before the upright and per-track filters."""
        return len(self._track)

    def add(self, det: Detections, frame_size: tuple[int, int],
            image: U8 | None = None) -> int:
        """Take one frame's detections (boxes in px of a ``frame_size`` (w, h) frame);
        ``image``: the frame, kept as an example for an overlay. Returns the boxes kept."""
        options = self.options
        w, h = frame_size
        if self.image_size is None:
            self.image_size = (w, h)
        w0, h0 = self.image_size
        sx, sy = w0 / w, h0 / h
        frame_index = self.frames
        self.frames += 1
        wanted = np.isin(np.array(det.labels, dtype=object), list(options.classes))
        det = det[wanted]
        n = len(det)
        self.boxes += n
        xyxy = det.xyxy.astype(np.float64).reshape(-1, 4)
        # The camera's pixels: tracks and observations of frames of any size agree.
        boxes = np.column_stack([(xyxy[:, 0] + 0.5) * sx - 0.5, (xyxy[:, 1] + 0.5) * sy - 0.5,
                                 (xyxy[:, 2] + 0.5) * sx - 0.5, (xyxy[:, 3] + 0.5) * sy - 0.5])
        ids, _ = self._tracker.step(boxes, list(det.labels), np.full(n, np.nan),
                                    np.zeros(n, bool))
        x1, y1, x2, y2 = (xyxy[:, i] for i in range(4))
        m = options.edge_margin_px
        confident = det.confidence >= options.min_confidence
        whole = (x1 >= m) & (y1 >= m) & (x2 <= w - 1 - m) & (y2 <= h - 1 - m)
        tall = (y2 - y1) >= options.min_height_px
        self._dropped["confidence"] += int((~confident).sum())
        self._dropped["whole"] += int((confident & ~whole).sum())
        self._dropped["small"] += int((confident & whole & ~tall).sum())
        aspect = (y2 - y1) / np.maximum(x2 - x1, 1e-6)
        min_move = options.min_move * math.hypot(w0, h0)
        cap = _CANDIDATES_PER_TRACK * options.max_per_track
        kept = 0
        for j in np.flatnonzero(confident & whole & tall).tolist():
            bx1, by1, bx2, by2 = (float(v) for v in boxes[j])
            u = 0.5 * (bx1 + bx2)
            foot = (u, by2)
            label = det.labels[j]
            key = f"{label}:{int(ids[j])}"
            last = self._last_foot.get(key)
            if last is not None and math.dist(last, foot) < min_move:
                self._dropped["still"] += 1
                continue
            if self._per_track.get(key, 0) >= cap or len(self._track) >= MAX_CANDIDATES:
                self._dropped["per_track"] += 1
                continue
            self._last_foot[key] = foot
            self._per_track[key] = self._per_track.get(key, 0) + 1
            self._head.append((u, by1))
            self._foot.append(foot)
            self._aspect.append(float(aspect[j]))
            self._track.append(key)
            self._label.append(label)
            self._frame.append(frame_index)
            kept += 1
        if image is not None and (self.example is None or (kept and frame_index % 10 == 0)):
            self.example = image
        return kept

    def collected(self) -> Collected:
        """The observations: the candidates through the upright and per-track filters."""
        options = self.options
        n = len(self._track)
        track = np.array(self._track, dtype=object)
        aspect = np.array(self._aspect, dtype=np.float64)
        person = np.array(self._label, dtype=object) == "person"
        _, index = np.unique(track, return_inverse=True) if n else (None, np.zeros(0, int))
        if options.min_person_aspect is not None:
            bar = np.full(n, options.min_person_aspect)
        else:
            medians = np.zeros(int(index.max()) + 1 if n else 0)
            by_track = np.argsort(index, kind="stable")
            starts = np.searchsorted(index[by_track], np.arange(len(medians)))
            if n:
                for t, group in enumerate(np.split(aspect[by_track], starts[1:])):
                    medians[t] = np.median(group)
            bar = np.maximum(ASPECT_FLOOR, options.aspect_share * medians[index])
        upright = ~person | (aspect >= bar)
        # The first max_per_track upright candidates of each track.
        order = np.zeros(n, dtype=np.int64)
        seen: dict[int, int] = {}
        for i in np.flatnonzero(upright).tolist():
            order[i] = seen.get(int(index[i]), 0)
            seen[int(index[i])] = order[i] + 1
        keep = upright & (order < options.max_per_track)
        dropped = dict(self._dropped)
        dropped["upright"] += int((~upright).sum())
        dropped["per_track"] += int((upright & ~keep).sum())
        rows = np.flatnonzero(keep)
        tracks = [self._track[i] for i in rows.tolist()]
        counts: dict[str, int] = {}
        for name in tracks:
            counts[name] = counts.get(name, 0) + 1
        return Collected(
            head_px=np.array(self._head, dtype=np.float64).reshape(-1, 2)[rows],
            foot_px=np.array(self._foot, dtype=np.float64).reshape(-1, 2)[rows],
            label=[self._label[i] for i in rows.tolist()], track=tracks,
            frame=[self._frame[i] for i in rows.tolist()],
            weight=np.array([counts[t] ** -0.25 for t in tracks], dtype=np.float64),
            frames=self.frames, boxes=self.boxes, image_size=self.image_size,
            dropped=dropped,
            aspect_median=float(np.median(aspect[person])) if person.any() else None,
            example=self.example,
        )


def collect_observations(
    frames: Iterable[tuple[str, U8]],
    detect: Callable[[U8], Detections],
    options: AutoOptions | None = None,
    *,
    image_size: tuple[int, int] | None = None,
    on_frame: Callable[[], object] | None = None,
) -> Collected:
    """Detect (``detect``: a BGR frame (H, W, 3) to its boxes) and collect over frames.

    on_frame: called once per frame (a progress bar's update), or None.
    Raises ValueError when a frame's size differs from the first one's.
    """
    collector = ObservationCollector(options, image_size)
    size: tuple[int, int] | None = None
    for name, image in frames:
        h, w = image.shape[:2]
        if size is None:
            size = (w, h)
        elif size != (w, h):
            raise ValueError(f"{name}: {w}x{h}, but earlier frames are {size[0]}x{size[1]}")
        collector.add(detect(image), (w, h), image)
        if on_frame is not None:
            on_frame()
    return collector.collected()


_OPTION_NAMES = {
    "cli": {"classes": "--classes", "min_confidence": "--min-confidence",
            "min_aspect": "--min-aspect"},
    "api": {"classes": "classes", "min_confidence": "min_confidence",
            "min_aspect": "min_aspect"},
}


def too_few_observations(found: Collected, options: AutoOptions, style: Style) -> str:
    """Why fewer than MIN_OBSERVATIONS boxes were kept: what each filter dropped, and what
    to change for the filter that dropped the most."""
    names = _OPTION_NAMES[style]
    kinds = "/".join(options.classes)
    head = (f"{found.frames} frames, {found.boxes} {kinds} boxes, {len(found.track)} "
            f"observations kept; need at least {MIN_OBSERVATIONS}")
    if found.frames == 0:
        return f"{head}: no frames yet"
    if found.boxes == 0:
        return (f"{head}: the detector found no {kinds} in the frames; have a person walk "
                f"through the view (or change {names['classes']})")
    words = {
        "confidence": f"confidence under {options.min_confidence:g}",
        "whole": "touching the image border",
        "small": f"under {options.min_height_px:g} px tall",
        "still": "not moving since the track's last observation",
        "upright": f"not upright ({options.upright_rule()})",
        "per_track": f"beyond {options.max_per_track} observations of one track",
    }
    counts = sorted(((k, v) for k, v in found.dropped.items() if v), key=lambda kv: -kv[1])
    dropped = "; ".join(f"{v} {words[k]}" for k, v in counts)
    top = counts[0][0] if counts else None
    advice = {
        "confidence": f"lower {names['min_confidence']} (now {options.min_confidence:g})",
        "whole": "keep the walker whole in the view",
        "small": "walk nearer the camera",
        "still": "walk through the view, from near to far",
        "per_track": "record more walks",
        None: "record the walker at more places",
    }
    if top == "upright":
        median = ("" if found.aspect_median is None
                  else f"; these boxes' median height/width is {found.aspect_median:.2f}")
        fix = (f"lower {names['min_aspect']}, the least height/width of a person box "
               f"(now {options.upright_rule()}{median})")
    else:
        fix = advice[top]
    return f"{head}. Dropped: {dropped or 'none'}. To keep more: {fix}"


def fit_collected(
    found: Collected,
    options: AutoOptions,
    *,
    image_size: tuple[int, int],
    K: F64 | None,
    distortion: tuple[DistortionModel, Sequence[float]] | None = None,
    fit_k1: bool | None = None,
    lines: Sequence[npt.ArrayLike] = (),
    height_m: float | None = None,
    prior: HeightPrior | None = None,
    sigma_px: float = 1.5,
    style: Style = "cli",
    progress: Callable[[str], None] | None = None,
) -> WalkFit:
    """The walk fit over collected observations: the one fit of ``calibrate auto`` and of a
    camera's calibration session.

    K: the full camera matrix (3, 3) (any fx, fy, skew and principal point) with its
    ``distortion`` (model, coefficients), used as given; None to fit the focal length
    (principal point at the centre). fit_k1, lines: a fitted radial k1 and the straight
    edges that constrain it (``fit_walk``; by default k1 is fitted when K is None).
    height_m: the walker's height for every observation, else ``prior`` (None: each
    class's own) per track. progress: told what the fit is doing (``fit_walk``). Raises
    CalibrationError with what to change.
    """
    if len(found.track) < MIN_OBSERVATIONS:
        raise CalibrationError(too_few_observations(found, options, style))
    priors: HeightPrior | list[HeightPrior] = (
        prior if prior is not None else [PRIORS.get(name, PRIORS["person"])
                                         for name in found.label])
    return fit_walk(
        found.head_px, found.foot_px, image_size, height_m=height_m, track=found.track,
        prior=priors, K=K, distortion=distortion, fit_k1=fit_k1, lines=lines,
        sigma_px=sigma_px, weight=found.weight, progress=progress,
    )


def profile_camera(profile: CameraProfile) -> tuple[F64, tuple[DistortionModel, list[float]]]:
    """(K, (distortion model, coefficients)) of a profile, for ``fit_collected``."""
    return (profile.intrinsics.matrix(),
            (profile.distortion.model, [float(c) for c in profile.distortion.coefficients]))


def calibration_record(fit: WalkFit, method: str) -> dict[str, Any]:
    """The profile's ``calibration`` block of a walk fit: the fitted parameters with their
    covariance, residual, rows kept, the fitted posture scatter, the model-error floor and
    the image region and depths the walk covered."""
    return {
        "method": method, "parameters": list(fit.parameters),
        "covariance": fit.covariance.tolist(), "rms_px": round(fit.rms_px, 4),
        "observations": len(fit.inlier), "inliers": int(fit.inlier.sum()),
        "posture_sigma_m": round(fit.posture_sigma_m, 4),
        "model_sigma_rel": round(fit.model_sigma_rel, 5), "coverage": fit.coverage,
    }


def detector_boxes(
    detector: DetectorLike, profile: CameraProfile, *, input_mode: str | None = None,
    classes: Iterable[str] | None = None,
) -> Callable[[U8], Detections]:
    """What the service detects in a frame of this camera (its input mode, confidence and
    classes; ``input_mode`` and ``classes`` override the profile's), as
    ``collect_observations`` takes."""
    from app.pipeline.estimate import estimate_frame
    from app.pipeline.options import EstimateOptions

    options = EstimateOptions.model_validate(
        {"input_mode": input_mode, "classes": None if classes is None else tuple(classes)})

    def detect(image: U8) -> Detections:
        return estimate_frame(image, profile, detector, options).detector_detections

    return detect

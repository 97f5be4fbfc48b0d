"""Per-object scores, the per-class error table (the paper's Table 2 shape) and the CSV."""

from __future__ import annotations

import csv
from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np
import numpy.typing as npt

from app.core.types import F64, I64, Mask
from app.evaluation.matching import KITTI_FAMILY

CSV_COLUMNS: tuple[str, ...] = (
    "frame", "type", "truncated", "occluded", "gt_height_m", "gt_distance_m", "matched", "iou",
    "label", "confidence", "est_height_m", "height_sigma_m", "est_distance_m",
)
TRACK_COLUMNS: tuple[str, ...] = ("gt_track_id", "track_id", "track_height_m")
# Table rows in this order; types without a COCO family (Tram, Misc) cannot be matched.
TYPE_ORDER: tuple[str, ...] = tuple(KITTI_FAMILY)


@dataclass(frozen=True)
class ObjectScores:
    """One entry per labelled object (N), matched or not, index-aligned arrays.

    Heights and distances in metres; NaN where the object was not matched or not measurable.
    ``label``/``confidence`` describe the matched detection ("" / NaN when unmatched).
    Tracking runs fill ``gt_track_id`` (the label's), ``track_id`` (the tracker's, -1 when
    none) and ``track_height_m`` (the track's robust height at that frame).
    """

    frame: I64
    type: tuple[str, ...]
    truncated: F64
    occluded: I64
    clean: Mask
    gt_height_m: F64
    gt_distance_m: F64
    matched: Mask
    iou: F64
    label: tuple[str, ...]
    confidence: F64
    est_height_m: F64
    height_sigma_m: F64
    est_distance_m: F64
    gt_track_id: I64
    track_id: I64
    track_height_m: F64

    def __len__(self) -> int:
        return len(self.type)

    @property
    def error_m(self) -> F64:
        """(N,) signed per-frame height error estimate − truth in metres (NaN if unmeasured)."""
        return self.est_height_m - self.gt_height_m

    @property
    def track_error_m(self) -> F64:
        """(N,) signed per-track height error in metres (NaN where no track height)."""
        return self.track_height_m - self.gt_height_m

    @classmethod
    def concat(cls, parts: Sequence[ObjectScores]) -> ObjectScores:
        """All objects of several frames, in order."""
        template = cls.empty()
        values: dict[str, object] = {}
        for f in fields(cls):
            items = [getattr(p, f.name) for p in (template, *parts)]
            if f.name in ("type", "label"):
                values[f.name] = tuple(x for item in items for x in item)
            else:
                values[f.name] = np.concatenate(items).astype(getattr(template, f.name).dtype)
        return cls(**values)  # type: ignore[arg-type]

    @classmethod
    def empty(cls) -> ObjectScores:
        """No objects."""
        f0, i0, b0 = np.zeros(0, np.float64), np.zeros(0, np.int64), np.zeros(0, np.bool_)
        return cls(
            frame=i0, type=(), truncated=f0, occluded=i0, clean=b0, gt_height_m=f0,
            gt_distance_m=f0, matched=b0, iou=f0, label=(), confidence=f0, est_height_m=f0,
            height_sigma_m=f0, est_distance_m=f0, gt_track_id=i0, track_id=i0,
            track_height_m=f0,
        )


@dataclass(frozen=True)
class ClassStats:
    """Height error of one class over its clean objects (metres unless ``_pct``).

    objects: clean labelled objects; matched: of those, matched to a box (recall =
    matched / objects); measured: matched with a finite height (the errors use these).
    std is the population standard deviation of the signed error; p90 is the 90th
    percentile of |error|. NaN where nothing was measured.
    """

    name: str
    objects: int
    matched: int
    measured: int
    recall: float
    mae_m: float
    mae_pct: float
    bias_m: float
    std_m: float
    min_error_m: float
    max_error_m: float
    p90_abs_error_m: float


def error_stats(name: str, objects: int, matched: int, error_m: F64, truth_m: F64) -> ClassStats:
    """Statistics of signed errors (K,) against true heights (K,), both in metres."""
    e = np.asarray(error_m, dtype=np.float64)
    nan = float("nan")
    recall = matched / objects if objects else nan
    if e.size == 0:
        return ClassStats(name, objects, matched, 0, recall, nan, nan, nan, nan, nan, nan, nan)
    abs_e = np.abs(e)
    return ClassStats(
        name=name,
        objects=objects,
        matched=matched,
        measured=int(e.size),
        recall=recall,
        mae_m=float(abs_e.mean()),
        mae_pct=float((abs_e / truth_m).mean() * 100.0),
        bias_m=float(e.mean()),
        std_m=float(e.std()),
        min_error_m=float(e.min()),
        max_error_m=float(e.max()),
        p90_abs_error_m=float(np.percentile(abs_e, 90)),
    )


def whole_track_heights(scores: ObjectScores) -> ObjectScores:
    """The scores with ``track_height_m`` replaced by each track's height at its last frame.

    The causal height (what ``/stream`` returns at a frame) only knows the past; a consumer
    that keeps a track to its end knows every frame's height, and the tracker's estimate
    at the track's last scored frame is its estimate over all of them (up to its history).
    Tracks are the tracker's ids (``track_id`` ≥ 0) over objects with a track height.
    """
    out = np.full(len(scores), np.nan)
    has = (scores.track_id >= 0) & np.isfinite(scores.track_height_m)
    index = np.flatnonzero(has)
    ids = scores.track_id[index]
    # Rows are in frame order: the last row of an id is its last frame.
    order = np.lexsort((scores.frame[index], ids))
    ids_sorted = ids[order]
    last = np.flatnonzero(np.append(ids_sorted[1:] != ids_sorted[:-1], True))
    final_ids, final_height = ids_sorted[last], scores.track_height_m[index[order][last]]
    out[index] = final_height[np.searchsorted(final_ids, ids)]
    return replace(scores, track_height_m=out)


def id_switches(scores: ObjectScores, *, clean_only: bool = False) -> int:
    """Identity switches (CLEAR MOT): times a labelled track's matched tracker id differs
    from the id it was last matched to, over its frames in order (unmatched frames skipped).
    ``clean_only`` counts over the clean boxes alone (a track's other frames skipped).
    """
    has = (scores.gt_track_id >= 0) & scores.matched & (scores.track_id >= 0)
    if clean_only:
        has &= scores.clean
    index = np.flatnonzero(has)
    order = index[np.lexsort((scores.frame[index], scores.gt_track_id[index]))]
    gt, ids = scores.gt_track_id[order], scores.track_id[order]
    same_track = gt[1:] == gt[:-1]
    return int(np.count_nonzero(same_track & (ids[1:] != ids[:-1])))


def false_measured_summary(false_labels: Sequence[tuple[str, ...]]) -> str:
    """One line: false measured objects per frame over the frames' class names, by class."""
    frames = len(false_labels)
    names = [name for labels in false_labels for name in labels]
    if frames == 0:
        return "false measured objects per frame: - (no frames)"
    counts: dict[str, int] = {}
    for name in names:
        counts[name] = counts.get(name, 0) + 1
    by_class = ", ".join(f"{n} {c}" for n, c in sorted(counts.items(), key=lambda x: -x[1]))
    return (f"false measured objects per frame: {len(names) / frames:.2f} ({len(names)} in "
            f"{frames} frames{': ' + by_class if by_class else ''}; measured boxes overlapping "
            "no labelled box of any type, DontCare included, at IoU >= 0.3)")


def class_statistics(
    scores: ObjectScores, *, track: bool = False, types: Sequence[str] | None = None
) -> list[ClassStats]:
    """One row per KITTI type that has clean objects (families only), then "all".

    ``track=True`` scores the per-track height instead of the per-frame one; ``types``
    limits the rows (and "all") to those KITTI types.
    """
    error = scores.track_error_m if track else scores.error_m
    kinds = np.array(scores.type, dtype=object)
    rows: list[ClassStats] = []
    scored = np.zeros(len(scores), np.bool_)
    for name in TYPE_ORDER if types is None else [t for t in TYPE_ORDER if t in types]:
        of_type = scores.clean & (kinds == name)
        if not of_type.any():
            continue
        scored |= of_type
        rows.append(_stats_of(name, of_type, scores, error))
    if rows:
        rows.append(_stats_of("all", scored, scores, error))
    return rows


def _stats_of(name: str, mask: Mask, scores: ObjectScores, error: F64) -> ClassStats:
    measured = mask & scores.matched & np.isfinite(error)
    return error_stats(
        name, int(mask.sum()), int((mask & scores.matched).sum()), error[measured],
        scores.gt_height_m[measured],
    )


def format_table(rows: Sequence[ClassStats], title: str = "") -> str:
    """The statistics as an aligned text table (errors in metres, MAE also in %)."""
    header = ("class", "objects", "matched", "recall", "measured", "MAE m", "MAE %", "bias m",
              "std m", "min m", "max m", "p90 |e| m")
    lines = [
        (r.name, str(r.objects), str(r.matched), _fmt(r.recall * 100, "{:.0f}%"),
         str(r.measured), _fmt(r.mae_m, "{:.3f}"), _fmt(r.mae_pct, "{:.1f}"),
         _fmt(r.bias_m, "{:+.3f}"), _fmt(r.std_m, "{:.3f}"), _fmt(r.min_error_m, "{:+.3f}"),
         _fmt(r.max_error_m, "{:+.3f}"), _fmt(r.p90_abs_error_m, "{:.3f}"))
        for r in rows
    ]
    widths = [max(len(h), *(len(line[i]) for line in lines)) for i, h in enumerate(header)]
    out = [title] if title else []
    out.append("  ".join(h.rjust(w) if i else h.ljust(w) for i, (h, w) in
                         enumerate(zip(header, widths, strict=True))))
    out.extend(
        "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in
                  enumerate(zip(line, widths, strict=True)))
        for line in lines
    )
    return "\n".join(out)


def _fmt(value: float, pattern: str) -> str:
    return "-" if not np.isfinite(value) else pattern.format(value)


def write_csv(scores: ObjectScores, path: str | Path, *, tracking: bool = False) -> None:
    """One row per labelled object with :data:`CSV_COLUMNS` (plus :data:`TRACK_COLUMNS`).

    Unmeasured numbers are written as empty cells so that a spreadsheet reads them as blank.
    """
    columns = CSV_COLUMNS + (TRACK_COLUMNS if tracking else ())
    with Path(path).open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(columns)
        for i in range(len(scores)):
            writer.writerow([_cell(scores, name, i) for name in columns])


def _cell(scores: ObjectScores, name: str, i: int) -> str:
    if name == "matched":
        return str(int(scores.matched[i]))
    value = getattr(scores, name)[i]
    if isinstance(value, str):
        return value
    if isinstance(value, np.integer):
        return str(int(value))
    number = float(value)
    if not np.isfinite(number):
        return ""
    return f"{number:.4f}" if name != "truncated" else f"{number:g}"


def draw_false_objects(
    image_bgr: npt.NDArray[np.uint8],
    labelled_xyxy: F64,
    false_xyxy: F64,
    false_labels: Sequence[str],
    false_height_m: F64,
) -> npt.NDArray[np.uint8]:
    """A copy of the frame (H, W, 3) with every labelled box (L, 4) px thin green
    (DontCare included) and every false measured object (F, 4) px red, captioned with its
    class, height (m) and box height (px): what a false-object count is made of."""
    import cv2

    out = image_bgr.copy()
    for x0, y0, x1, y1 in np.round(labelled_xyxy).astype(int).tolist():
        cv2.rectangle(out, (x0, y0), (x1, y1), (0, 200, 0), 1)
    for (x0, y0, x1, y1), label, height in zip(
        np.round(false_xyxy).astype(int).tolist(), false_labels, false_height_m.tolist(),
        strict=True,
    ):
        cv2.rectangle(out, (x0, y0), (x1, y1), (0, 0, 255), 2)
        caption = f"{label} {height:.2f} m {y1 - y0}px"
        cv2.putText(out, caption, (x0, max(12, y0 - 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (0, 0, 255), 1, cv2.LINE_AA)
    return out

"""Raw ONNX outputs -> candidate boxes in model-input pixels, one decoder per model layout.

Layouts (B = batch; C = classes; N = anchors or cells):

- ``nanodet``: for each stride s in {8, 16, 32}, class scores (B, g², C) with the sigmoid
  already applied and box distributions (B, g², 4·K) (left, top, right, bottom, K bins each);
  softmax over the bins, the expectation times s is the distance of that side from the cell
  centre ((i mod gw) + 0.5)·s, (⌊i / gw⌋ + 0.5)·s. Outputs are matched by shape, never by name.
- ``yolov5``: (B, N, 5 + C): cx, cy, w, h, objectness, class scores.
- ``yolov8`` (also YOLO11): (B, 4 + C, N): cx, cy, w, h, class scores.
- ``nms`` (end-to-end exports): (B, K, 6): x1, y1, x2, y2, score, class.

Every decoder keeps, per cell/anchor, the best class, and only where its score exceeds
the confidence threshold, before any per-box work: that filter is what keeps decoding cheap.
A low threshold (``conf=0`` passes every cell) would defeat it, so each decoder keeps at
most ``limit`` cells per output (`MAX_CANDIDATES`, the best scores), like a detector's
usual top-k before NMS: a 640x360 frame at ``conf=0`` takes about 1.6 times an ordinary
frame's CPU, not 2.4 times (postprocess 80 -> 20 ms on two cores).
Of the cells that pass it also keeps the ``TOP_K`` best classes and their scores (the
second opinions a size-aware relabelling weighs: a 20 cm "person" whose runner-up is
"bottle"), found on those few hundred rows only.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from app.core.types import F32, I64

Dim = int | str | None

LAYOUTS = ("nanodet", "yolov5", "yolov8", "nms")
NANODET_REG_DIMS = (44, 32)  # 4 sides x 11 bins (this model), 4 x 8 (upstream reg_max 7)
#: Classes (best first) whose scores each candidate box keeps.
TOP_K = 3
#: Candidate cells a decoder keeps per model output, best scores first (NanoDet's own
#: nms_pre is 1000 per image).
MAX_CANDIDATES = 1000


@dataclass(frozen=True)
class Candidates:
    """Boxes that passed the confidence threshold, before NMS.

    batch: (M,) int64 index of the image in the batch; xyxy: (M, 4) float32 model-input px;
    score: (M,) float32; class_id: (M,) int64; top_class, top_score: (M, K) int64 and
    float32, the K best classes of each box and their scores, best first (column 0 is
    class_id and score), or None where the layout gives one class per box.
    """

    batch: I64
    xyxy: F32
    score: F32
    class_id: I64
    top_class: I64 | None = None
    top_score: F32 | None = None

    def __len__(self) -> int:
        return int(self.score.shape[0])

    def take(self, index: I64) -> Candidates:
        """The candidates at ``index`` (M',) int64, their top classes included."""
        return Candidates(
            self.batch[index], self.xyxy[index], self.score[index], self.class_id[index],
            None if self.top_class is None else self.top_class[index],
            None if self.top_score is None else self.top_score[index],
        )


def top_classes(scores: F32, k: int = TOP_K) -> tuple[I64, F32]:
    """scores (M, C) -> the k (at most C) best class ids (M, k) int64 and their scores
    (M, k) float32, best first."""
    k = min(k, scores.shape[1])
    part = np.argpartition(-scores, k - 1, axis=1)[:, :k] if k < scores.shape[1] else (
        np.broadcast_to(np.arange(scores.shape[1]), scores.shape).copy())
    picked = np.take_along_axis(scores, part, axis=1)
    order = np.argsort(-picked, axis=1, kind="stable")
    return (np.take_along_axis(part, order, axis=1).astype(np.int64),
            np.take_along_axis(picked, order, axis=1).astype(np.float32))


def _is_int(d: Dim) -> bool:
    return isinstance(d, int) and d > 0


def detect_layout(shapes: Sequence[Sequence[Dim]], num_classes: int | None = None) -> str:
    """Name the layout of a model from its output shapes (symbolic dims may be str/None).

    Raises ValueError naming the shapes when none fits.
    """
    if len(shapes) >= 2 and len(shapes) % 2 == 0 and all(len(s) == 3 for s in shapes):
        return "nanodet"
    if len(shapes) >= 1 and len(shapes[0]) == 3:
        _, a, b = shapes[0]
        if b == 6 and (not _is_int(a) or int(a) <= 1000):  # type: ignore[arg-type]
            return "nms"
        if _is_int(a) and _is_int(b):
            return "yolov8" if int(a) < int(b) else "yolov5"  # type: ignore[arg-type]
        if _is_int(a) and (num_classes is None or a == 4 + num_classes):
            return "yolov8"  # channels fixed, anchors dynamic
        if _is_int(b) and (num_classes is None or b == 5 + num_classes):
            return "yolov5"
    raise ValueError(
        f"cannot tell the model layout from its output shapes {[list(s) for s in shapes]}; "
        f"pass layout= one of {LAYOUTS}"
    )


def _cxcywh_to_xyxy(b: F32) -> F32:
    half = b[:, 2:4] * 0.5
    return np.concatenate([b[:, :2] - half, b[:, :2] + half], axis=1).astype(np.float32)


def _best_rows(best: F32, conf: float, limit: int) -> I64:
    """Indices (M ≤ limit,) of the rows whose ``best`` score exceeds ``conf``, in order; the
    ``limit`` best of them when more pass."""
    rows = np.flatnonzero(best > conf)
    if rows.size > limit:
        rows = np.sort(rows[np.argpartition(-best[rows], limit - 1)[:limit]])
    return rows.astype(np.int64)


def _best_class(
    scores: F32, conf: float, limit: int = MAX_CANDIDATES
) -> tuple[I64, I64, F32, I64, I64, F32]:
    """scores (B, N, C) -> batch (M,), anchor (M,), best score (M,), best class (M,), top
    classes (M, K) and their scores (M, K) where the best class score exceeds ``conf``, at
    most ``limit`` cells (the best scores).

    The cells are found from one flat comparison, not a max over the class axis first: a
    reduction over 80 classes per cell is the slow part in numpy, and only a few hundred of
    the (B·N) cells pass (1.0 -> 0.3 ms for 7040 cells of which 254 pass). When more than
    ``limit`` scores pass (a threshold near 0), the per-cell maximum picks the cells.
    """
    batch, cells, classes = scores.shape
    flat = scores.reshape(batch * cells, classes)
    hits = np.flatnonzero(flat.reshape(-1) > conf)
    if hits.size > limit:
        rows = _best_rows(flat.max(axis=1), conf, limit)
    else:
        rows = np.unique(hits // classes)
    passed = flat[rows]
    top_cls, top_score = top_classes(passed)
    return (
        (rows // cells).astype(np.int64), (rows % cells).astype(np.int64),
        top_score[:, 0].copy(), top_cls[:, 0].copy(), top_cls, top_score,
    )


def decode_yolov5(out: F32, conf: float, limit: int = MAX_CANDIDATES) -> Candidates:
    """(B, N, 5 + C) -> Candidates; score = objectness × class score; at most ``limit``
    anchors (the best objectness)."""
    obj = out[..., 4]
    flat = _best_rows(obj.reshape(-1), conf, limit)  # a box passes only if its objectness does
    b, n = flat // obj.shape[1], flat % obj.shape[1]
    rows = out[b, n]
    scores = rows[:, 5:] * rows[:, 4:5]
    top_cls, top_score = top_classes(scores)
    ok = top_score[:, 0] > conf
    return Candidates(
        b[ok].astype(np.int64), _cxcywh_to_xyxy(rows[ok, :4]), top_score[ok, 0],
        top_cls[ok, 0], top_cls[ok], top_score[ok],
    )


def decode_yolov8(out: F32, conf: float, limit: int = MAX_CANDIDATES) -> Candidates:
    """(B, 4 + C, N) -> Candidates, at most ``limit``."""
    cls_scores = out[:, 4:, :].transpose(0, 2, 1)
    b, n, score, cls, top_cls, top_score = _best_class(cls_scores, conf, limit)
    boxes = out[b, :4, n]
    return Candidates(b, _cxcywh_to_xyxy(boxes), score, cls, top_cls, top_score)


def decode_nms(out: F32, conf: float, limit: int = MAX_CANDIDATES) -> Candidates:
    """(B, K, 6) -> Candidates (already suppressed by the model; NMS again is harmless), at
    most ``limit``."""
    flat = _best_rows(out[..., 4].reshape(-1), conf, limit)
    b, k = flat // out.shape[1], flat % out.shape[1]
    rows = out[b, k]
    return Candidates(
        b.astype(np.int64),
        rows[:, :4].astype(np.float32),
        rows[:, 4].astype(np.float32),
        rows[:, 5].astype(np.int64),
    )


@lru_cache(maxsize=32)
def _nanodet_cells(
    height: int, width: int, counts: tuple[int, ...]
) -> tuple[F32, F32, tuple[int, ...]]:
    """Cell centres (Σg², 2) px and strides (Σg²,) px of all levels, for an input size.

    ``counts`` are the cells per level in output order; the stride of a level is the one
    whose grid (H/s)·(W/s) has that many cells.
    """
    centres, strides, level_strides = [], [], []
    for count in counts:
        stride = round(((height * width) / count) ** 0.5)
        gh, gw = height // stride, width // stride
        if gh * gw != count:
            raise ValueError(f"{count} NanoDet cells do not fit a {width}x{height} input")
        i = np.arange(count)
        centres.append(np.stack([(i % gw + 0.5) * stride, (i // gw + 0.5) * stride], axis=1))
        strides.append(np.full(count, stride, np.float32))
        level_strides.append(stride)
    return (
        np.concatenate(centres).astype(np.float32),
        np.concatenate(strides),
        tuple(level_strides),
    )


def split_nanodet_outputs(
    outs: Sequence[F32], num_classes: int | None
) -> tuple[list[F32], list[F32]]:
    """Pair score and distribution outputs by their cell count; returns (scores, regs) lists
    in the same level order. The distribution is the output whose last dim is not the class
    count (or, without a class count, is one of NANODET_REG_DIMS)."""
    by_cells: dict[int, list[F32]] = {}
    for o in outs:
        by_cells.setdefault(o.shape[1], []).append(o)
    scores, regs = [], []
    for cells in sorted(by_cells, reverse=True):
        pair = by_cells[cells]
        if len(pair) != 2:
            raise ValueError(f"NanoDet outputs {[o.shape for o in outs]}: no pair for {cells}")
        a, b = pair
        if num_classes is not None and a.shape[2] != b.shape[2]:
            a_is_cls = a.shape[2] == num_classes
        else:
            a_is_cls = b.shape[2] in NANODET_REG_DIMS
        scores.append(a if a_is_cls else b)
        regs.append(b if a_is_cls else a)
    return scores, regs


def decode_nanodet(
    outs: Sequence[F32], input_hw: tuple[int, int], conf: float, num_classes: int | None,
    limit: int = MAX_CANDIDATES,
) -> Candidates:
    """NanoDet multi-output -> Candidates, for an input of ``input_hw`` (H, W) px; at most
    ``limit`` per level."""
    scores, regs = split_nanodet_outputs(outs, num_classes)
    counts = tuple(s.shape[1] for s in scores)
    centres, strides, _ = _nanodet_cells(input_hw[0], input_hw[1], counts)
    # Threshold level by level: concatenating the (B, Σg², C) scores first would copy them all
    # (tens of MB for a batch of tiles) only to keep a few hundred cells.
    offsets = np.cumsum((0, *counts[:-1]))
    picked = [
        (_best_class(s, conf, limit), r, int(o))
        for s, r, o in zip(scores, regs, offsets, strict=True)
    ]
    b = np.concatenate([p[0] for p, _, _ in picked])
    n = np.concatenate([p[1] + o for p, _, o in picked])
    score = np.concatenate([p[2] for p, _, _ in picked])
    cls = np.concatenate([p[3] for p, _, _ in picked])
    top_cls = np.concatenate([p[4] for p, _, _ in picked])
    top_score = np.concatenate([p[5] for p, _, _ in picked])
    bins = regs[0].shape[2] // 4
    dist = np.concatenate([r[p[0], p[1]] for p, r, _ in picked]).reshape(-1, 4, bins)
    # Softmax over the bins, then the expected bin index = distance in strides.
    dist = np.exp(dist - dist.max(axis=2, keepdims=True))
    dist /= dist.sum(axis=2, keepdims=True)
    ltrb = (dist @ np.arange(bins, dtype=np.float32)) * strides[n, None]
    c = centres[n]
    xyxy = np.concatenate([c - ltrb[:, :2], c + ltrb[:, 2:]], axis=1).astype(np.float32)
    return Candidates(b, xyxy, score, cls, top_cls, top_score)


def decode(
    layout: str,
    outs: Sequence[F32],
    input_hw: tuple[int, int],
    conf: float,
    num_classes: int | None,
    limit: int = MAX_CANDIDATES,
) -> Candidates:
    """Dispatch to the decoder of ``layout``; boxes in model-input px, at most ``limit``
    per output (per level for NanoDet)."""
    if layout == "nanodet":
        return decode_nanodet(outs, input_hw, conf, num_classes, limit)
    if layout == "yolov5":
        return decode_yolov5(outs[0], conf, limit)
    if layout == "yolov8":
        return decode_yolov8(outs[0], conf, limit)
    if layout == "nms":
        return decode_nms(outs[0], conf, limit)
    raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")

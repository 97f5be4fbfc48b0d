"""Overlapping square tiles over a frame, and merging their boxes so no object counts twice.

A tile is a square of ``side_px`` frame pixels; neighbours overlap by at least ``overlap``
of a side. An object cut by an interior tile edge appears as a fragment in one tile and (when
it fits in the overlap) whole in the next. Merging, in frame pixels:

1. class-aware NMS in which boxes that do not touch an interior edge ("whole") outrank every
   fragment, so a confident fragment can never suppress the whole box;
2. each surviving fragment links to the same-class box that contains most of it
   (intersection over the fragment's area ≥ ``contain``), or to another fragment it
   intersects whose extent along the cut edge agrees (1-D IoU ≥ 0.7): the two halves of an
   object wider than the overlap;
3. per linked group: the whole boxes if the group has any, else the union of the fragments
   (an object larger than the overlap, cut in every tile, is reassembled).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from app.core.types import F32, I64, Mask
from app.detection.boxes import box_area, box_intersection
from app.detection.nms import nms


@dataclass(frozen=True)
class TileGrid:
    """Tiles of one frame.

    xyxy_px: (T, 4) int64 frame px of each tile, clipped to the frame (edge tiles of a frame
    smaller than a tile are smaller than ``side_px``). interior: (T, 4) bool, whether the
    left, top, right, bottom edge of each tile lies inside the frame (another tile covers
    beyond it). side_px: tile side in frame px.
    """

    xyxy_px: I64
    interior: Mask
    side_px: int

    def __len__(self) -> int:
        return int(self.xyxy_px.shape[0])


def _starts(length: int, side: int, overlap_px: int) -> list[int]:
    """Evenly spread tile starts along an axis so every gap is ≤ side - overlap_px."""
    if length <= side:
        return [0]
    n = math.ceil((length - overlap_px) / (side - overlap_px))
    return [round(v) for v in np.linspace(0, length - side, n)]


def tile_side_px(width: int, height: int, model_px: int, *, max_rows: int = 2,
                 overlap: float = 0.25) -> int:
    """Tile side in frame px: the model size (native pixels) unless the frame's short side
    needs more than ``max_rows`` tiles, then larger tiles (downscaled into the model) so the
    tile count stays bounded for 1080p and 4K frames."""
    short = min(width, height)
    needed = short / (max_rows - (max_rows - 1) * overlap)
    return max(model_px, math.ceil(needed))


def tile_grid(width: int, height: int, side_px: int, *, overlap: float = 0.25) -> TileGrid:
    """Row-major grid of square tiles of ``side_px`` covering a width x height frame."""
    overlap_px = round(side_px * overlap)
    xs = _starts(width, side_px, overlap_px)
    ys = _starts(height, side_px, overlap_px)
    x0, y0 = np.meshgrid(np.array(xs), np.array(ys))
    x0, y0 = x0.reshape(-1), y0.reshape(-1)
    x1, y1 = np.minimum(x0 + side_px, width), np.minimum(y0 + side_px, height)
    xyxy = np.stack([x0, y0, x1, y1], axis=1).astype(np.int64)
    interior = np.stack([x0 > 0, y0 > 0, x1 < width, y1 < height], axis=1)
    return TileGrid(xyxy, interior, side_px)


def touches_interior_edge(
    xyxy: F32, tile_index: I64, grid: TileGrid, margin_px: float
) -> Mask:
    """(N,) whether each box (frame px) lies within ``margin_px`` of an interior edge of the
    tile it was found in (``tile_index`` (N,); -1 = not from a tile, never cut)."""
    from_tile = tile_index >= 0
    t = np.where(from_tile, tile_index, 0)
    edges = grid.xyxy_px[t].astype(np.float32)
    near = np.stack(
        [
            xyxy[:, 0] <= edges[:, 0] + margin_px,
            xyxy[:, 1] <= edges[:, 1] + margin_px,
            xyxy[:, 2] >= edges[:, 2] - margin_px,
            xyxy[:, 3] >= edges[:, 3] - margin_px,
        ],
        axis=1,
    )
    return from_tile & (near & grid.interior[t]).any(axis=1)


def inside_any_tile(xyxy: F32, grid: TileGrid, margin_px: float) -> Mask:
    """(N,) whether each box (frame px) lies inside some tile, at least ``margin_px`` from
    that tile's interior edges (a frame edge needs no margin: nothing lies beyond it)."""
    if len(grid) == 0 or len(xyxy) == 0:
        return np.zeros(len(xyxy), bool)
    edges = grid.xyxy_px.astype(np.float32)
    inset = np.where(grid.interior, margin_px, 0.0).astype(np.float32)
    lo, hi = edges[:, :2] + inset[:, :2], edges[:, 2:] - inset[:, 2:]
    above_lo = np.all(xyxy[:, None, :2] >= lo[None], axis=2)
    below_hi = np.all(xyxy[:, None, 2:] <= hi[None], axis=2)
    result: Mask = np.any(above_lo & below_hi, axis=1)
    return result


def held_by_a_crossing_box(
    xyxy: F32,
    class_id: I64,
    tile_index: I64,
    grid: TileGrid,
    margin_px: float,
    *,
    contain: float = 0.8,
) -> Mask:
    """(N,) whether each tile box is a fragment by another look: a box of the same class
    from outside the tiles (``tile_index`` -1, the whole-frame pass) holds at least
    ``contain`` of its area and reaches across an interior edge of its tile.

    Why: a detector often ends a cut object's box short of the tile edge (on the pitched
    scene camera, a person 4 m away cut by the band's bottom edge came out 10 px above it,
    beyond the edge margin); the whole-frame pass, which sees the object go on past the
    edge, tells that it is a fragment.
    """
    from_tile = np.flatnonzero(tile_index >= 0)
    other = np.flatnonzero(tile_index < 0)
    result = np.zeros(len(xyxy), bool)
    if len(from_tile) == 0 or len(other) == 0:
        return result
    tiles = grid.xyxy_px[tile_index[from_tile]].astype(np.float32)  # (F, 4)
    inset = np.where(grid.interior[tile_index[from_tile]], margin_px, np.inf).astype(np.float32)
    big = xyxy[other]
    # (F, O): the other box passes an interior edge of the fragment's tile by the margin.
    crosses = (
        (big[None, :, 0] < tiles[:, None, 0] - inset[:, None, 0])
        | (big[None, :, 1] < tiles[:, None, 1] - inset[:, None, 1])
        | (big[None, :, 2] > tiles[:, None, 2] + inset[:, None, 2])
        | (big[None, :, 3] > tiles[:, None, 3] + inset[:, None, 3])
    )
    share = box_intersection(xyxy[from_tile], big) / np.maximum(
        box_area(xyxy[from_tile]), 1e-9)[:, None]
    same = class_id[from_tile][:, None] == class_id[other][None, :]
    result[from_tile] = (crosses & same & (share >= contain)).any(axis=1)
    return result


def _extent_iou(a: F32, b: F32, axis: int) -> F32:
    """(N, M) IoU of the boxes' 1-D extents along x (axis 0) or y (axis 1)."""
    lo_a, hi_a = a[:, None, axis], a[:, None, axis + 2]
    lo_b, hi_b = b[None, :, axis], b[None, :, axis + 2]
    inter = np.clip(np.minimum(hi_a, hi_b) - np.maximum(lo_a, lo_b), 0, None)
    union = np.maximum(hi_a, hi_b) - np.minimum(lo_a, lo_b)
    iou: F32 = inter / np.maximum(union, 1e-9)
    return iou


def _components(n: int, a: I64, b: I64) -> I64:
    """Connected-component label (n,) of an undirected graph given by edges a[k]-b[k]."""
    label = np.arange(n)
    while True:
        low = np.minimum(label[a], label[b])
        new = label.copy()
        np.minimum.at(new, a, low)
        np.minimum.at(new, b, low)
        new = new[new]  # jump to the root's label
        if np.array_equal(new, label):
            return label
        label = new


def merge_tile_boxes_indexed(
    xyxy: F32,
    score: F32,
    class_id: I64,
    cut: Mask,
    *,
    iou: float = 0.45,
    contain: float = 0.5,
    max_det: int = 300,
    prefer: Mask | None = None,
) -> tuple[F32, F32, I64, I64]:
    """Merge boxes from all tiles (frame px, (N, 4)); ``cut`` (N,) marks fragments.

    prefer: (N,) boxes that outrank the others of their kind (whole or fragment) whatever
    the scores: those found at native resolution, whose edges are the more precise.
    Returns xyxy (K, 4), score (K,), class_id (K,), best score first, K ≤ max_det, and
    (K,) int64 the input box each output comes from (for a union of fragments, its most
    confident fragment), so per-box data such as the detector's other class scores can
    follow the merge."""
    # Whole boxes outrank fragments whatever their scores (scores are ≤ 1).
    rank = score + (~cut).astype(np.float32) * 4.0
    if prefer is not None:
        rank = rank + prefer.astype(np.float32) * 2.0
    keep = nms(xyxy, rank, class_id, iou=iou, max_det=len(score))
    xyxy, score, class_id, cut = xyxy[keep], score[keep], class_id[keep], cut[keep]
    n = len(score)
    if n == 0 or not cut.any():
        return xyxy[:max_det], score[:max_det], class_id[:max_det], keep[:max_det]

    frag = np.flatnonzero(cut)
    inter = box_intersection(xyxy[frag], xyxy)
    share = inter / np.maximum(box_area(xyxy[frag]), 1e-9)[:, None]
    # Two fragments of one object cut by the same edge: they intersect (in the overlap) and
    # agree on their extent along the edge, though neither holds most of the other.
    along = np.maximum(_extent_iou(xyxy[frag], xyxy, 0), _extent_iou(xyxy[frag], xyxy, 1))
    share = np.where(cut[None, :] & (inter > 0) & (along >= 0.7), 1.0, share)
    share[np.arange(len(frag)), frag] = 0.0  # not itself
    share[class_id[frag][:, None] != class_id[None, :]] = 0.0
    partner = share.argmax(axis=1)
    linked = share[np.arange(len(frag)), partner] >= contain
    label = _components(n, frag[linked], partner[linked])

    group_has_whole = np.zeros(n, bool)
    np.logical_or.at(group_has_whole, label, ~cut)
    # Groups with a whole box keep their whole boxes; fragment-only groups become one union.
    is_whole_member = ~cut
    union_groups = np.unique(label[~group_has_whole[label]])
    lo = np.full((n, 2), np.inf, np.float32)
    hi = np.full((n, 2), -np.inf, np.float32)
    np.minimum.at(lo, label, xyxy[:, :2])
    np.maximum.at(hi, label, xyxy[:, 2:])
    # The most confident member of each group: sorted by group, then score descending.
    order = np.lexsort((-score, label))
    first = np.ones(n, bool)
    first[1:] = label[order][1:] != label[order][:-1]
    best_member = np.zeros(n, np.int64)
    best_member[label[order][first]] = order[first]
    out_xyxy = np.concatenate(
        [xyxy[is_whole_member], np.concatenate([lo, hi], axis=1)[union_groups]]
    ).astype(np.float32)
    source = np.concatenate(
        [np.flatnonzero(is_whole_member), best_member[union_groups]]).astype(np.int64)
    out_score = score[source].astype(np.float32)
    out_cls = class_id[source].astype(np.int64)
    # A reassembled union can now overlap another box: one last plain NMS.
    final = nms(out_xyxy, out_score, out_cls, iou=iou, max_det=max_det)
    return out_xyxy[final], out_score[final], out_cls[final], keep[source[final]]

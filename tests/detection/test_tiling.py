"""Tile grids and merging boxes across tile edges."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from app.detection.tiling import (
    TileGrid,
    held_by_a_crossing_box,
    merge_tile_boxes_indexed,
    tile_grid,
    tile_side_px,
    touches_interior_edge,
)


@pytest.mark.parametrize(
    ("w", "h", "count"), [(1280, 720, 8), (1242, 375, 4), (416, 416, 1), (512, 512, 4)]
)
def test_grid_covers_the_frame_with_overlap(w: int, h: int, count: int) -> None:
    grid = tile_grid(w, h, 416)
    assert len(grid) == count
    covered = np.zeros((h, w), np.int32)
    for x0, y0, x1, y1 in grid.xyxy_px.tolist():
        covered[y0:y1, x0:x1] += 1
    assert covered.min() >= 1
    # Horizontal neighbours overlap by at least a quarter tile.
    xs = sorted(set(grid.xyxy_px[:, 0].tolist()))
    assert all(b - a <= 416 - 104 for a, b in itertools.pairwise(xs))


def test_big_frames_get_bigger_tiles_not_more_rows() -> None:
    assert tile_side_px(1280, 720, 416) == 416  # two rows of native-pixel tiles
    side = tile_side_px(3840, 2160, 416)
    assert len(set(tile_grid(3840, 2160, side).xyxy_px[:, 1].tolist())) == 2


def test_interior_edges() -> None:
    grid = tile_grid(1242, 375, 416)
    # A box at the frame's left border is not cut; one at tile 0's right edge (x=416) is.
    boxes = np.array([[0, 100, 50, 200], [380, 100, 416, 200], [380, 100, 416, 200]],
                     np.float32)
    cut = touches_interior_edge(boxes, np.array([0, 0, -1]), grid, margin_px=8)
    assert cut.tolist() == [False, True, False]


def _merge(boxes: list[list[float]], cls: list[int], cut: list[bool],
           score: list[float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    xyxy, _score, class_id, _ = merge_tile_boxes_indexed(
        np.array(boxes, np.float32).reshape(-1, 4),
        np.array(score or [0.9] * len(boxes), np.float32),
        np.array(cls, np.int64),
        np.array(cut, bool),
    )
    return xyxy, class_id


def test_fragment_of_an_object_seen_whole_is_not_counted_twice() -> None:
    # Car [380, 100, 460, 160]: tile 0 ends at 416 and sees its left part (a fragment),
    # the next tile sees it whole. The fragment even scores higher: it must still lose.
    xyxy, _ = _merge([[380, 100, 416, 160], [380, 100, 460, 160]], [2, 2], [True, False],
                     score=[0.95, 0.6])
    np.testing.assert_allclose(xyxy, [[380, 100, 460, 160]])


def test_object_larger_than_the_overlap_is_reassembled() -> None:
    # A bus cut in both tiles: left part up to 416, right part from 312; one union box.
    xyxy, _ = _merge([[200, 80, 416, 200], [312, 82, 600, 198]], [5, 5], [True, True])
    np.testing.assert_allclose(xyxy, [[200, 80, 600, 200]])


def test_neighbours_and_other_classes_stay_apart() -> None:
    # Two whole people side by side; a fragment of another class inside one of them.
    xyxy, cls = _merge(
        [[100, 100, 150, 250], [152, 100, 200, 250], [110, 120, 140, 200]],
        [0, 0, 26],
        [False, False, True],
    )
    assert len(xyxy) == 3
    assert sorted(cls.tolist()) == [0, 0, 26]


def test_merge_of_nothing() -> None:
    xyxy, cls = _merge([], [], [])
    assert xyxy.shape == (0, 4) and cls.shape == (0,)


def test_a_tile_box_held_by_a_box_crossing_its_tile_edge_is_a_fragment() -> None:
    grid = TileGrid(np.array([[0, 100, 1280, 450]]), np.array([[False, True, False, True]]), 416)
    boxes = np.array([
        [600, 150, 900, 440],  # band box, 10 px above the bottom edge
        [598, 148, 905, 590],  # whole-frame box of the same object, past the edge
        [100, 200, 160, 300],  # band box with no crossing partner
        [95, 195, 165, 305],   # whole-frame box around it, inside the band
        [600, 150, 900, 440],  # band box of another class under the crossing box
    ], np.float32)
    tile_index = np.array([0, -1, 0, -1, 0])
    class_id = np.array([0, 0, 0, 0, 2])
    got = held_by_a_crossing_box(boxes, class_id, tile_index, grid, 8.0)
    assert got.tolist() == [True, False, False, False, False]


def test_merged_boxes_say_which_input_box_they_come_from() -> None:
    """A union of fragments comes from its most confident fragment, a whole box from
    itself: the box's other class scores follow it through the merge."""
    boxes = np.array([[200, 80, 416, 200], [312, 82, 600, 198], [700, 90, 760, 200]],
                     np.float32)
    xyxy, score, cls, source = merge_tile_boxes_indexed(
        boxes, np.array([0.4, 0.7, 0.9], np.float32), np.array([5, 5, 0], np.int64),
        np.array([True, True, False]))
    np.testing.assert_allclose(xyxy, [[700, 90, 760, 200], [200, 80, 600, 200]])
    assert source.tolist() == [2, 1]
    np.testing.assert_allclose(score, [0.9, 0.7])
    assert cls.tolist() == [0, 5]

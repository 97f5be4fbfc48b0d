"""Annotated frames stay readable with 40 objects: labels never overlap; junk is faint."""

from __future__ import annotations

import itertools

import numpy as np
from scenes import scene_profile

from app.detection.types import Detections
from app.pipeline.annotate import draw_result, label_slots, place_labels
from app.pipeline.estimate import measure
from app.pipeline.options import EstimateOptions


def _overlap(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3])


def test_forty_crowded_labels_never_overlap() -> None:
    rng = np.random.default_rng(3)
    xy = rng.uniform([0, 100], [1200, 600], (40, 2))
    boxes = np.concatenate([xy, xy + rng.uniform([20, 40], [60, 120], (40, 2))], axis=1)
    slots = label_slots(boxes, np.full((40, 2), [110.0, 20.0]))
    order = np.argsort(-rng.uniform(size=40))
    chosen = place_labels(slots, order, (1280, 720))
    rects = [slots[i, c] for i, c in enumerate(chosen) if c >= 0]
    assert len(rects) >= 20  # most objects keep a label
    assert not any(_overlap(a, b) for a, b in itertools.combinations(rects, 2))
    assert all(r[0] >= 0 and r[1] >= 0 and r[2] <= 1280 and r[3] <= 720 for r in rects)


def test_the_more_confident_object_keeps_the_only_free_place() -> None:
    # Two identical boxes filling the frame's width: every slot of one covers the other's.
    boxes = np.array([[0.0, 50.0, 100.0, 80.0]] * 2)
    slots = label_slots(boxes, np.full((2, 2), [100.0, 200.0]))
    slots[:, 1:] = -1.0  # leave each object a single slot, the same one
    slots[:, 0] = [0.0, 0.0, 100.0, 20.0]
    assert place_labels(slots, np.array([1, 0]), (100, 100)).tolist() == [-1, 0]
    assert place_labels(slots, np.array([0, 1]), (100, 100)).tolist() == [0, -1]


def test_implausible_objects_are_drawn_faint_and_unlabelled() -> None:
    profile = scene_profile(0.0)
    f, cy, z = 1000.0, 360.0, 8.0
    foot = cy + f * 1.5 / z
    names = ("person",)
    # A 1.75 m walker and a 0.3 m "person" side by side, same confidence.
    det = Detections(np.array([[300, foot - f * 1.75 / z, 360, foot],
                               [800, foot - f * 0.3 / z, 840, foot]], np.float32),
                     np.array([0.5, 0.5], np.float32), np.zeros(2, np.int64), names)
    result = measure(det, profile, EstimateOptions(), width=1280, height=720)
    black = np.zeros((720, 1280, 3), np.uint8)
    out = draw_result(result, black).astype(int)
    walker_edge = out[int(foot) - 50, 299:302].max()
    cone_edge = out[int(foot) - 10, 799:802].max()
    assert walker_edge > 150 and 0 < cone_edge < 100
    # The walker has a filled label above its box; nothing is written above the cone.
    label_row = out[int(foot - f * 1.75 / z) - 10, 300:360]
    assert (label_row == [60, 200, 60]).all(axis=1).sum() > 10
    assert out[int(foot - f * 0.3 / z) - 12: int(foot - f * 0.3 / z) - 2, 790:900].max() == 0

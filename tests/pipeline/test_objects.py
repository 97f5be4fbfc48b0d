"""One container of a frame's objects: columns checked on construction, one select, where and
splice over every column, and the JSON object fields written from one list."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from app.detection.coco import COCO80
from app.pipeline.objects import (
    COLUMNS,
    MEASUREMENTS,
    OBJECT_KEYS,
    REQUIRED,
    Objects,
    object_rows,
)
from app.schemas import MeasuredObject, MeasuredPoint

SIZES = [0, 1, 4]


def _objects(n: int, *, optional: bool = True) -> Objects:
    """n objects with distinct values in every column (and every optional one)."""
    rng = np.random.default_rng(n)
    x = rng.uniform(0, 500, n)
    y = rng.uniform(0, 300, n)
    xyxy = np.stack([x, y, x + 40, y + 100], axis=1)
    height = rng.uniform(0.5, 2.0, n)
    height[::3] = np.nan
    columns: dict[str, Any] = {
        "xyxy": xyxy, "confidence": rng.uniform(0.3, 1, n),
        "class_id": rng.integers(0, 80, n), "foot_px": xyxy[:, [0, 3]],
        "head_px": xyxy[:, [0, 1]], "in_roi": rng.random(n) > 0.3,
        "distance_m": rng.uniform(3, 30, n), "ground_xz_m": rng.uniform(-5, 30, (n, 2)),
        "height_m": height, "height_sigma_m": rng.uniform(0, 0.1, n),
        "height_sigma_pixel_m": rng.uniform(0, 0.1, n),
        "height_sigma_calibration_m": rng.uniform(0, 0.1, n),
        "reason": np.array([None if np.isfinite(h) else "outside_roi" for h in height], object),
        "class_names": COCO80,
    }
    if optional:
        top = rng.integers(0, 80, (n, 3))
        columns.update(
            top_class_id=top, top_score=rng.uniform(0, 1, (n, 3)),
            height_raw_m=height + 0.01, detector_class_id=top[:, 0],
            label_confidence=rng.uniform(0, 1, n), keypoints_used=rng.random(n) > 0.5,
            track_id=np.arange(n) - 1, track_height_m=height - 0.01,
        )
    return Objects(**columns)


def _same(a: Objects, b: Objects) -> bool:
    for name in COLUMNS:
        x, y = getattr(a, name), getattr(b, name)
        if (x is None) != (y is None):
            return False
        if x is not None and not (x.shape == y.shape and all(
                (p == q) or (p != p and q != q) for p, q in zip(
                    x.reshape(-1).tolist(), y.reshape(-1).tolist(), strict=True))):
            return False
    return a.class_names == b.class_names


@pytest.mark.parametrize("n", SIZES)
def test_every_column_has_one_row_per_object(n: int) -> None:
    objects = _objects(n)
    assert len(objects) == n
    for name, (dtype, trailing) in COLUMNS.items():
        value = getattr(objects, name)
        assert value.dtype == dtype, name
        assert value.shape[0] == n and value.ndim == 1 + len(trailing), name


@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize(("name", "bad", "expected"), [
    ("foot_px", lambda n: np.zeros((n, 3)), "foot_px must have shape ({n}, 2) for {n} "
     "objects, got ({n}, 3)"),
    ("height_m", lambda n: np.zeros(n + 1), "height_m must have shape ({n},) for {n} "
     "objects, got ({m},)"),
    ("top_class_id", lambda n: np.zeros(n, np.int64), "top_class_id must have shape ({n}, K) "
     "for {n} objects, got ({n},)"),
    ("track_id", lambda n: np.zeros((n, 1), np.int64), "track_id must have shape ({n},) for "
     "{n} objects, got ({n}, 1)"),
])
def test_a_column_of_the_wrong_shape_says_what_it_expected(
    n: int, name: str, bad: Any, expected: str
) -> None:
    with pytest.raises(ValueError) as info:
        dataclasses.replace(_objects(n), **{name: bad(n)})
    assert str(info.value) == expected.format(n=n, m=n + 1)


@pytest.mark.parametrize("n", SIZES)
def test_pairs_and_class_ids_are_checked(n: int) -> None:
    objects = _objects(n)
    with pytest.raises(ValueError, match="top_class_id and top_score come together"):
        dataclasses.replace(objects, top_score=None)
    with pytest.raises(ValueError, match="track_id and track_height_m come together"):
        dataclasses.replace(objects, track_height_m=None)
    with pytest.raises(ValueError, match="top_score must have the shape of top_class_id"):
        dataclasses.replace(objects, top_score=np.zeros((n, 2), np.float32))
    if n:
        with pytest.raises(ValueError, match=r"class_id must lie in \[0, 80\)"):
            dataclasses.replace(objects, class_id=np.full(n, 80))


@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("optional", [True, False])
def test_a_mask_and_indices_select_the_same_rows_of_every_column(n: int, optional: bool) -> None:
    objects = _objects(n, optional=optional)
    mask = np.arange(n) % 2 == 0
    by_mask, by_index = objects[mask], objects.select(np.flatnonzero(mask))
    assert _same(by_mask, by_index) and len(by_mask) == int(mask.sum())
    for name in COLUMNS:
        value = getattr(objects, name)
        if value is None:
            assert getattr(by_mask, name) is None
        else:
            np.testing.assert_array_equal(getattr(by_mask, name), value[mask])
    assert _same(objects[::-1][::-1], objects)
    assert _same(objects, _objects(n, optional=optional)), "selection leaves the original"


@pytest.mark.parametrize("n", SIZES)
def test_a_wrong_selection_is_refused(n: int) -> None:
    objects = _objects(n)
    with pytest.raises(ValueError, match=rf"a mask over {n} objects must have shape \({n},\)"):
        objects[np.ones(n + 1, np.bool_)]
    with pytest.raises(IndexError, match="out of range"):
        objects[np.array([n])]
    with pytest.raises(ValueError, match="1-D integer indices"):
        objects[np.array([0.5])]


@pytest.mark.parametrize("n", SIZES)
def test_where_sets_the_masked_rows_of_the_named_columns(n: int) -> None:
    objects = _objects(n)
    mask = np.arange(n) % 2 == 1
    reasons = np.full(n, "duplicate", object)
    out = objects.where(mask, height_m=np.nan, reason=reasons)
    assert np.isnan(out.height_m[mask]).all()
    np.testing.assert_array_equal(out.height_m[~mask], objects.height_m[~mask])
    assert out.reason[mask].tolist() == ["duplicate"] * int(mask.sum())
    assert out.reason[~mask].tolist() == objects.reason[~mask].tolist()
    np.testing.assert_array_equal(out.xyxy, objects.xyxy)
    assert objects.where(np.zeros(n, np.bool_), height_m=0.0) is objects
    with pytest.raises(ValueError, match="'height' is not a column of Objects"):
        objects.where(np.ones(n, np.bool_), height=0.0)
    with pytest.raises(ValueError, match="track_id is None for this frame"):
        _objects(n, optional=False).where(np.ones(n, np.bool_), track_id=-1)
    if n:
        with pytest.raises(ValueError, match=f"must be a scalar or have {n} rows"):
            objects.where(np.ones(n, np.bool_), height_m=np.zeros(n + 2))


@pytest.mark.parametrize("n", SIZES)
def test_splice_replaces_rows_in_every_column(n: int) -> None:
    objects = _objects(n)
    rows = np.flatnonzero(np.arange(n) % 2 == 0)
    other = _objects(n)[rows]
    other = dataclasses.replace(other, height_m=other.height_m + 1.0,
                                foot_px=other.foot_px - 3.0)
    out = objects.splice(rows, other)
    assert _same(out[rows], other)
    rest = np.setdiff1d(np.arange(n), rows)
    assert _same(out[rest], objects[rest])
    with pytest.raises(ValueError, match=f"{rows.size} rows to replace, other has"):
        objects.splice(rows, _objects(n + 3))
    with pytest.raises(ValueError, match="keypoints_used is None in other only"):
        objects.splice(rows, dataclasses.replace(other, keypoints_used=None))


@pytest.mark.parametrize("n", SIZES)
def test_detections_and_heights_round_trip(n: int) -> None:
    objects = _objects(n)
    again = Objects.from_parts(objects.detections, objects.heights("vertical"))
    assert _same(again, dataclasses.replace(
        objects, height_raw_m=None, detector_class_id=None, label_confidence=None,
        keypoints_used=None, track_id=None, track_height_m=None))
    assert _same(objects.measured_as(objects.heights("mohe")), objects)
    assert set(MEASUREMENTS) <= set(COLUMNS) and set(MEASUREMENTS) <= REQUIRED


def test_the_empty_container_has_every_required_column() -> None:
    empty = Objects.empty(COCO80)
    assert len(empty) == 0 and empty.labels == [] and object_rows(empty) == []
    for name in REQUIRED:
        assert getattr(empty, name).shape[0] == 0, name
    assert len(Objects.empty(COCO80)[np.zeros(0, np.bool_)]) == 0


def test_the_json_object_fields_are_the_schema_fields() -> None:
    assert set(OBJECT_KEYS) == set(MeasuredObject.model_fields)
    # POST /measure's objects are the measurement part of them, named alike.
    assert set(MeasuredPoint.model_fields) <= set(OBJECT_KEYS)
    assert len(OBJECT_KEYS) == len(set(OBJECT_KEYS))


@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("optional", [True, False])
def test_each_row_is_a_valid_json_object(n: int, optional: bool) -> None:
    objects = _objects(n, optional=optional)
    rows = object_rows(objects)
    assert len(rows) == n
    for row in rows:
        assert list(row) == [k for k in OBJECT_KEYS if k in row], "fields in list order"
        MeasuredObject.model_validate(row)
        if not optional:
            assert not {"detector_label", "label_confidence", "measured_from"} & set(row)


@pytest.mark.parametrize("n", SIZES)
def test_with_columns_checks_what_it_replaces(n: int) -> None:
    objects = _objects(n, optional=False)
    tracked = objects.with_columns(track_id=np.arange(n), track_height_m=np.ones(n))
    assert tracked.track_id is not None and tracked.track_id.dtype == np.int64
    assert objects.track_id is None, "the original keeps its columns"
    with pytest.raises(ValueError, match=rf"keypoints_used must have shape \({n},\) for {n} "
                       rf"objects, got \({n + 1},\)"):
        objects.with_columns(keypoints_used=np.ones(n + 1, np.bool_))
    with pytest.raises(ValueError, match="track_id and track_height_m come together"):
        objects.with_columns(track_id=np.arange(n))
    with pytest.raises(ValueError, match="height_m is required"):
        objects.with_columns(height_m=None)
    with pytest.raises(ValueError, match="'heights' is not a column"):
        objects.with_columns(heights=np.zeros(n))

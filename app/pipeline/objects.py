"""The objects of one frame: one container of index-aligned arrays, keyed by field.

Every per-object fact the pipeline produces — the detector's box, score and classes, the
geometry's foot, head, distance and height with its σ, the plausibility reason, the
size-aware label, the keypoints, the track — is one column of `Objects`, each of N rows.
The stages change the container as a whole:

* ``objects[index]`` (a boolean mask or row indices) keeps those rows, in every column;
* ``objects.where(mask, height_m=np.nan, ...)`` sets some columns at the masked rows;
* ``objects.splice(rows, other)`` replaces those rows with ``other``'s, in every column;
* ``objects.with_columns(track_id=..., ...)`` replaces whole columns.

Construction checks every column's dtype and shape (N, ...) and says which column has
which shape where one is wrong.

A column either has a value for every row or, for the optional ones, is None for the frame
(no top classes, nothing relabelled, no pose asked for, not tracked). `OBJECT_FIELDS` is
the one list of the JSON object fields (/estimate, /stream, ``mohe estimate --json``), each
with how its values come from the columns; `object_rows` writes them.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from app.core.types import F32, F64, I64, Mask
from app.detection.types import Detections
from app.geometry.henet import HeightEstimates

#: Object arrays (reason): a str or None per row.
Obj = npt.NDArray[np.object_]
#: Rows to select: a (N,) boolean mask, row indices, or a slice.
Index = npt.NDArray[np.bool_] | npt.NDArray[np.int64] | Sequence[int] | slice

#: Metadata key of a column: (dtype, trailing shape), None in the shape for any width.
_COLUMN = "column"


def _column(dtype: type[np.generic], *trailing: int | None) -> dict[str, Any]:
    """The field metadata of a column: one array of N rows (``trailing``: a row's shape)."""
    return {_COLUMN: (np.dtype(dtype), trailing)}


@dataclass(frozen=True)
class Objects:
    """N objects of one frame, every column index-aligned (row i is one object).

    xyxy: (N, 4) float32 box x1 y1 x2 y2, px of the frame. confidence: (N,) the detector's
    score. class_id: (N,) the label (indices into ``class_names``), after size-aware
    relabelling. foot_px, head_px: (N, 2) undistorted foot and head points, px (from the
    box edges, or the keypoints where ``keypoints_used``). in_roi: (N,) the foot inside the
    camera's ROI. distance_m: (N,) depth of the foot along the optical axis.
    ground_xz_m: (N, 2) the foot on the ground, m. height_m: (N,) NaN where not measurable
    or implausible. height_sigma_m and its parts height_sigma_pixel_m and
    height_sigma_calibration_m: (N,) m. reason: (N,) object, why height_m is NaN, or None.

    Optional (None for the whole frame): top_class_id, top_score (N, K) the detector's K
    best classes; height_raw_m (N,) the height before the plausibility check (None: not
    checked); detector_class_id (N,) the detector's own class (None: none relabelled);
    label_confidence (N,) the label's posterior share (None: no top classes);
    keypoints_used (N,) foot and head from keypoints (None: no pose asked for);
    track_id (N,) int64, -1 for none, and track_height_m (N,) (None: not tracked).
    """

    xyxy: F32 = field(metadata=_column(np.float32, 4))
    confidence: F32 = field(metadata=_column(np.float32))
    class_id: I64 = field(metadata=_column(np.int64))
    foot_px: F64 = field(metadata=_column(np.float64, 2))
    head_px: F64 = field(metadata=_column(np.float64, 2))
    in_roi: Mask = field(metadata=_column(np.bool_))
    distance_m: F64 = field(metadata=_column(np.float64))
    ground_xz_m: F64 = field(metadata=_column(np.float64, 2))
    height_m: F64 = field(metadata=_column(np.float64))
    height_sigma_m: F64 = field(metadata=_column(np.float64))
    height_sigma_pixel_m: F64 = field(metadata=_column(np.float64))
    height_sigma_calibration_m: F64 = field(metadata=_column(np.float64))
    reason: Obj = field(metadata=_column(np.object_))
    class_names: tuple[str, ...] = ()
    top_class_id: I64 | None = field(default=None, metadata=_column(np.int64, None))
    top_score: F32 | None = field(default=None, metadata=_column(np.float32, None))
    height_raw_m: F64 | None = field(default=None, metadata=_column(np.float64))
    detector_class_id: I64 | None = field(default=None, metadata=_column(np.int64))
    label_confidence: F64 | None = field(default=None, metadata=_column(np.float64))
    keypoints_used: Mask | None = field(default=None, metadata=_column(np.bool_))
    track_id: I64 | None = field(default=None, metadata=_column(np.int64))
    track_height_m: F64 | None = field(default=None, metadata=_column(np.float64))

    def __post_init__(self) -> None:
        xyxy = np.asarray(self.xyxy, np.float32)
        n = xyxy.shape[0] if xyxy.ndim >= 1 and xyxy.size else 0
        for name, spec in _SPECS.items():
            value = getattr(self, name)
            if value is not None:
                array = _checked(name, value, n, *spec)
                if array is not value:
                    object.__setattr__(self, name, array)
        if type(self.class_names) is not tuple:
            object.__setattr__(self, "class_names", tuple(self.class_names))
        self._check_pairs(n)

    def _check_pairs(self, n: int) -> None:
        for name in REQUIRED:
            if getattr(self, name) is None:
                raise ValueError(f"{name} is required: an array of shape ({n}, ...)")
        if (self.top_class_id is None) != (self.top_score is None):
            raise ValueError("top_class_id and top_score come together (both or neither)")
        if self.top_class_id is not None and self.top_score is not None:
            if self.top_score.shape != self.top_class_id.shape:
                raise ValueError(f"top_score must have the shape of top_class_id "
                                 f"{self.top_class_id.shape}, got {self.top_score.shape}")
            if self.top_class_id.shape[1] < 1:
                raise ValueError(f"top_class_id must have shape ({n}, K >= 1), "
                                 f"got {self.top_class_id.shape}")
        if (self.track_id is None) != (self.track_height_m is None):
            raise ValueError("track_id and track_height_m come together (both or neither)")
        known = len(self.class_names)
        for name in ("class_id", "top_class_id", "detector_class_id"):
            ids = getattr(self, name)
            # As unsigned, a negative id is larger than any class count: one reduction.
            if known and ids is not None and ids.size and ids.view(np.uint64).max() >= known:
                raise ValueError(f"{name} must lie in [0, {known}), "
                                 f"got values {ids.min()}..{ids.max()}")

    # -- building --------------------------------------------------------------------------

    @classmethod
    def from_parts(cls, detections: Detections, heights: HeightEstimates) -> Objects:
        """The objects of index-aligned boxes and their height estimates."""
        return cls(
            xyxy=detections.xyxy, confidence=detections.confidence,
            class_id=detections.class_id, class_names=detections.class_names,
            top_class_id=detections.top_class_id, top_score=detections.top_score,
            **_measurements(heights),
        )

    @classmethod
    def empty(cls, class_names: Sequence[str] = ()) -> Objects:
        """No objects: every required column with 0 rows."""
        zeros = {name: np.zeros((0, *(w or 0 for w in trailing)), dtype)
                 for name, (dtype, trailing) in COLUMNS.items() if name in REQUIRED}
        return cls(**zeros, class_names=tuple(class_names))

    def measured_as(self, heights: HeightEstimates) -> Objects:
        """These objects with every measurement column (foot, head, ROI, distance, ground,
        height, σ, reason) taken from ``heights``, N rows like these."""
        return self.with_columns(**_measurements(heights))

    def with_columns(self, **columns: Any) -> Objects:
        """These objects with the named columns replaced (N rows each; None drops an
        optional column), checked as on construction."""
        n = len(self)
        changes: dict[str, Any] = {}
        for name, value in columns.items():
            if name not in _SPECS:
                raise ValueError(f"{name!r} is not a column of Objects; columns: "
                                 f"{', '.join(COLUMNS)}")
            changes[name] = None if value is None else _checked(name, value, n, *_SPECS[name])
        out = self._derived(changes)
        out._check_pairs(n)
        return out

    # -- selecting and changing rows -------------------------------------------------------

    def __len__(self) -> int:
        return int(self.xyxy.shape[0])

    def __getitem__(self, index: Index) -> Objects:
        """The objects a (N,) boolean mask or row indices select, every column."""
        rows = self._rows(index)
        selected: dict[str, Any] = {
            name: None if (value := getattr(self, name)) is None else value[rows]
            for name in COLUMNS
        }
        return self._derived(selected)

    select = __getitem__

    def where(self, mask: Index, **values: Any) -> Objects:
        """These objects with the named columns set to ``values`` (a scalar, or N rows) at
        the rows ``mask`` selects; every other row and column unchanged."""
        for name in values:
            if name not in COLUMNS:
                raise ValueError(f"{name!r} is not a column of Objects; columns: "
                                 f"{', '.join(COLUMNS)}")
            if getattr(self, name) is None:
                raise ValueError(f"{name} is None for this frame: nothing to set")
        chosen = np.zeros(len(self), np.bool_)
        chosen[self._rows(mask)] = True
        if not chosen.any():
            return self
        changes: dict[str, Any] = {}
        for name, value in values.items():
            old = getattr(self, name)
            new = np.asarray(value, old.dtype)
            if new.ndim and new.shape[0] != len(self):
                raise ValueError(f"{name} values must be a scalar or have {len(self)} rows, "
                                 f"got {new.shape}")
            changes[name] = np.where(chosen.reshape(-1, *[1] * (old.ndim - 1)), new, old)
        return self._derived(changes)

    def splice(self, rows: Index, other: Objects) -> Objects:
        """These objects with the rows ``rows`` selects replaced by ``other``'s rows, in
        order, in every column (a column must be present in both or in neither)."""
        index = self._rows(rows)
        count = int(np.count_nonzero(index)) if index.dtype == np.bool_ else int(index.size)
        if len(other) != count:
            raise ValueError(f"splice: {count} rows to replace, other has {len(other)}")
        if other.class_names != self.class_names:
            raise ValueError("splice: other has different class_names")
        changes: dict[str, Any] = {}
        for name in COLUMNS:
            old, new = getattr(self, name), getattr(other, name)
            if old is None and new is None:
                continue
            if old is None or new is None:
                raise ValueError(f"splice: {name} is None in "
                                 f"{'these objects' if old is None else 'other'} only")
            out = np.array(old, copy=True)
            out[index] = new
            changes[name] = out
        return self._derived(changes)

    def _derived(self, changes: dict[str, Any]) -> Objects:
        """A copy with ``changes``, columns this container's own operations made from
        checked columns (same rows, dtypes and widths): not checked again."""
        out = object.__new__(type(self))
        out.__dict__.update(self.__dict__)
        out.__dict__.update(changes)
        return out

    def _rows(self, index: Index) -> npt.NDArray[np.bool_] | npt.NDArray[np.int64]:
        if isinstance(index, slice):
            return np.arange(len(self))[index]
        rows = np.asarray(index)
        if rows.dtype == np.bool_:
            if rows.shape != (len(self),):
                raise ValueError(f"a mask over {len(self)} objects must have shape "
                                 f"({len(self)},), got {rows.shape}")
            return rows
        if rows.size == 0:
            return np.zeros(0, np.int64)
        if not np.issubdtype(rows.dtype, np.integer) or rows.ndim != 1:
            raise ValueError(f"rows must be a (N,) bool mask or 1-D integer indices, "
                             f"got {rows.dtype} {rows.shape}")
        if rows.min() < -len(self) or rows.max() >= len(self):
            raise IndexError(f"row indices {rows.min()}..{rows.max()} out of range for "
                             f"{len(self)} objects")
        return rows.astype(np.int64)

    # -- views -----------------------------------------------------------------------------

    @property
    def labels(self) -> list[str]:
        """Class name of each object (the id as text where the model has no names)."""
        names = self.class_names
        return [names[i] if i < len(names) else str(i) for i in self.class_id.tolist()]

    @property
    def detections(self) -> Detections:
        """The boxes, scores and classes as `Detections`."""
        return Detections(self.xyxy, self.confidence, self.class_id, self.class_names,
                          self.top_class_id, self.top_score)

    def heights(self, method: str) -> HeightEstimates:
        """The measurement columns as `HeightEstimates` of ``method``."""
        values = {name: getattr(self, name) for name in MEASUREMENTS}
        values["reason"] = tuple(self.reason.tolist())
        return HeightEstimates(**values, method=method)  # type: ignore[arg-type]


#: Every column of `Objects` and its (dtype, trailing row shape).
COLUMNS: dict[str, tuple[np.dtype[Any], tuple[int | None, ...]]] = {
    f.name: f.metadata[_COLUMN] for f in dataclasses.fields(Objects) if _COLUMN in f.metadata
}
#: Column -> (dtype, trailing shape, whether every trailing width is fixed), for the checks.
_SPECS: dict[str, tuple[np.dtype[Any], tuple[int | None, ...], bool]] = {
    name: (dtype, trailing, None not in trailing) for name, (dtype, trailing) in COLUMNS.items()}
#: The columns every frame has.
REQUIRED: frozenset[str] = frozenset(
    f.name for f in dataclasses.fields(Objects)
    if _COLUMN in f.metadata and f.default is dataclasses.MISSING
)
#: The columns the geometry measures (every field of `HeightEstimates` but the method).
MEASUREMENTS: tuple[str, ...] = tuple(
    f.name for f in dataclasses.fields(HeightEstimates) if f.name != "method")


def _checked(name: str, value: Any, n: int, dtype: np.dtype[Any],
             trailing: tuple[int | None, ...], fixed: bool) -> npt.NDArray[Any]:
    """``value`` as the column ``name`` of ``n`` rows; ValueError naming the shapes."""
    array = (value if type(value) is np.ndarray and value.dtype == dtype
             else np.asarray(value, dtype))
    shape = array.shape
    if fixed and n == 0 and shape == (0,) and trailing:
        array = array.reshape(0, *trailing)
        shape = array.shape
    if len(shape) != 1 + len(trailing) or shape[0] != n or (fixed and shape[1:] != trailing):
        expected = ", ".join([str(n), *("K" if w is None else str(w) for w in trailing)])
        raise ValueError(f"{name} must have shape ({expected}{',' if not trailing else ''}) "
                         f"for {n} objects, got {shape}")
    return array


def _measurements(heights: HeightEstimates) -> dict[str, Any]:
    values = {name: getattr(heights, name) for name in MEASUREMENTS}
    values["reason"] = np.array(heights.reason, dtype=object).reshape(-1)
    return values


# -- the JSON object ---------------------------------------------------------------------

#: A value the JSON object of that row leaves out (detector_label where it is the label).
ABSENT: Any = object()


def _finite_or_none(values: npt.ArrayLike, digits: int) -> list[float | None]:
    rounded = np.round(np.asarray(values, np.float64), digits)
    return [None if not math.isfinite(v) else v for v in rounded.tolist()]


def _rounded(values: npt.ArrayLike, digits: int) -> list[Any]:
    out: list[Any] = np.round(np.asarray(values, np.float64), digits).tolist()
    return out


#: What the measurement fields are read from: a frame's objects, or the heights of given
#: head/foot points (POST /measure, ``mohe estimate --points``).
Measured = Objects | HeightEstimates


def _finite_rows(values: npt.ArrayLike, digits: int) -> list[Any]:
    """(N, K) values rounded, one list per row; non-finite values are None."""
    array = np.round(np.asarray(values, np.float64), digits)
    out: list[Any] = array.tolist()
    if not np.isfinite(array).all():
        out = [[v if math.isfinite(v) else None for v in row] for row in out]
    return out


def _measured_only(o: Measured, values: F64) -> list[float | None]:
    return _finite_or_none(np.where(np.isfinite(o.height_m), values, np.nan), 4)


def _ground(o: Measured) -> list[Any]:
    ground = np.round(o.ground_xz_m, 4)
    ok = np.all(np.isfinite(ground), axis=1).tolist()
    return [row if good else None for row, good in zip(ground.tolist(), ok, strict=True)]


def _track_ids(o: Objects) -> list[int | None]:
    if o.track_id is None:
        return [None] * len(o)
    return [t if t >= 0 else None for t in o.track_id.tolist()]


def _detector_labels(o: Objects) -> list[Any] | None:
    if o.detector_class_id is None:
        return None
    names = o.class_names
    return [ABSENT if own == now else (names[own] if own < len(names) else str(own))
            for own, now in zip(o.detector_class_id.tolist(), o.class_id.tolist(), strict=True)]


#: The measurement's fields, written alike for a frame's objects and for given points:
#: (field, its values for the N rows).
_MEASUREMENT: dict[str, Callable[[Measured], Sequence[Any]]] = {
    "foot_px": lambda o: _finite_rows(o.foot_px, 2),
    "head_px": lambda o: _finite_rows(o.head_px, 2),
    "in_roi": lambda o: o.in_roi.tolist(),
    "distance_m": lambda o: _finite_or_none(o.distance_m, 4),
    "ground_xz_m": _ground,
    "height_m": lambda o: _finite_or_none(o.height_m, 4),
    "height_sigma_m": lambda o: _measured_only(o, o.height_sigma_m),
    "height_sigma_pixel_m": lambda o: _measured_only(o, o.height_sigma_pixel_m),
    "height_sigma_calibration_m": lambda o: _measured_only(o, o.height_sigma_calibration_m),
    "reason": lambda o: list(o.reason),
}
#: The JSON object of each row, in the order its fields are written: (field, its values
#: for the N rows, or None where the frame leaves the field out of every object).
OBJECT_FIELDS: tuple[tuple[str, Callable[[Objects], Sequence[Any] | None]], ...] = (
    ("label", lambda o: o.labels),
    ("class_id", lambda o: o.class_id.tolist()),
    ("confidence", lambda o: _rounded(o.confidence, 4)),
    ("box", lambda o: _rounded(o.xyxy, 2)),
    *((key, _MEASUREMENT[key]) for key in (
        "foot_px", "head_px", "in_roi", "distance_m", "ground_xz_m", "height_m")),
    ("height_raw_m", lambda o: _finite_or_none(
        o.height_m if o.height_raw_m is None else o.height_raw_m, 4)),
    *((key, _MEASUREMENT[key]) for key in (
        "height_sigma_m", "height_sigma_pixel_m", "height_sigma_calibration_m", "reason")),
    ("track_id", _track_ids),
    ("track_height_m", lambda o: [None] * len(o) if o.track_height_m is None
     else _finite_or_none(o.track_height_m, 4)),
    ("detector_label", _detector_labels),
    ("label_confidence", lambda o: None if o.label_confidence is None
     else _rounded(o.label_confidence, 4)),
    ("measured_from", lambda o: None if o.keypoints_used is None
     else ["keypoints" if used else "box" for used in o.keypoints_used.tolist()]),
)
#: The fields of POST /measure's objects: the measurement part of `OBJECT_FIELDS`.
MEASUREMENT_KEYS: tuple[str, ...] = tuple(_MEASUREMENT)
#: The fields written only for some objects of a frame (their values hold ABSENT).
SPARSE_FIELDS: frozenset[str] = frozenset({"detector_label"})
#: The JSON object's field names.
OBJECT_KEYS: tuple[str, ...] = tuple(key for key, _ in OBJECT_FIELDS)


def object_rows(objects: Objects) -> list[dict[str, Any]]:
    """One JSON object per row, with the fields of `OBJECT_FIELDS` the frame has."""
    columns = [(key, values) for key, encode in OBJECT_FIELDS
               if (values := encode(objects)) is not None]
    keys = [key for key, _ in columns]
    # Every column has one value per row: zip without the length check.
    rows = [dict(zip(keys, row))  # noqa: B905
            for row in zip(*(values for _, values in columns))]  # noqa: B905
    for key, _ in columns:
        if key in SPARSE_FIELDS:
            for row in rows:
                if row[key] is ABSENT:
                    del row[key]
    return rows


def measurement_rows(measured: Measured) -> list[dict[str, Any]]:
    """One JSON object per row with the measurement's fields only (`MEASUREMENT_KEYS`),
    written as in `object_rows`."""
    columns = [values(measured) for values in _MEASUREMENT.values()]
    return [dict(zip(MEASUREMENT_KEYS, row, strict=True))
            for row in zip(*columns, strict=True)]

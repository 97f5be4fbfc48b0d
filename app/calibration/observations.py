"""Head/foot point tables: the CSV users click or export (``head_u,head_v,foot_u,foot_v``).

A header row names the columns, in any order; ``height_m`` (the object's height in metres)
and ``track`` (any label: rows of one person share it) are optional and other columns are
ignored. Pixels are raw image pixels (distorted, as the frame shows them).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from app.calibration.errors import CalibrationError
from app.core.types import F64

POINT_COLUMNS = ("head_u", "head_v", "foot_u", "foot_v")


@dataclass(frozen=True, eq=False)
class PointTable:
    """head_px, foot_px: (N, 2) raw pixels; height_m: (N,) metres or None when the file has
    no such column; track: N labels or None."""

    head_px: F64
    foot_px: F64
    height_m: F64 | None
    track: npt.NDArray[np.str_] | None

    def __len__(self) -> int:
        return int(self.head_px.shape[0])


def read_points_csv(path: str | Path) -> PointTable:
    """Read a head/foot table; CalibrationError names the file, row and column at fault."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise CalibrationError(f"{p}: {exc.strerror or exc}") from exc
    rows = [r for r in csv.reader(text.splitlines()) if any(c.strip() for c in r)]
    if not rows:
        raise CalibrationError(f"{p}: empty; expected a header {','.join(POINT_COLUMNS)}")
    header = [c.strip().lower() for c in rows[0]]
    missing = [c for c in POINT_COLUMNS if c not in header]
    if missing:
        raise CalibrationError(
            f"{p}: the header {rows[0]} lacks {missing}; expected columns "
            f"{','.join(POINT_COLUMNS)}[,height_m][,track]"
        )
    wanted = [*POINT_COLUMNS, *(c for c in ("height_m",) if c in header)]
    index = {c: header.index(c) for c in wanted}
    track_col = header.index("track") if "track" in header else None
    values = np.empty((len(rows) - 1, len(wanted)))
    tracks: list[str] = []
    for r, row in enumerate(rows[1:], start=2):
        for k, name in enumerate(wanted):
            cell = row[index[name]].strip() if index[name] < len(row) else ""
            try:
                value = float(cell)
            except ValueError:
                raise CalibrationError(
                    f"{p}: row {r}, column {name}: {cell!r} is not a number") from None
            if not math.isfinite(value):
                raise CalibrationError(f"{p}: row {r}, column {name}: {cell!r} is not finite")
            values[r - 2, k] = value
        if track_col is not None:
            tracks.append(row[track_col].strip() if track_col < len(row) else "")
    height = None
    if "height_m" in index:
        height = values[:, 4].copy()
        bad = np.flatnonzero(~(height > 0))
        if bad.size:
            raise CalibrationError(
                f"{p}: row {int(bad[0]) + 2}, column height_m: must be > 0 m, got {height[bad[0]]}"
            )
    return PointTable(
        head_px=values[:, 0:2].copy(), foot_px=values[:, 2:4].copy(), height_m=height,
        track=None if track_col is None else np.array(tracks),
    )


def write_points_csv(path: str | Path, table: PointTable) -> None:
    """Write a table in the form `read_points_csv` reads (heights and tracks when present)."""
    columns = list(POINT_COLUMNS)
    if table.height_m is not None:
        columns.append("height_m")
    if table.track is not None:
        columns.append("track")
    lines = [",".join(columns)]
    for i in range(len(table)):
        cells = [repr(float(v)) for v in (*table.head_px[i], *table.foot_px[i])]
        if table.height_m is not None:
            cells.append(repr(float(table.height_m[i])))
        if table.track is not None:
            cells.append(str(table.track[i]))
        lines.append(",".join(cells))
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")

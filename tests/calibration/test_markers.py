"""Marker CSV reading."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.calibration.errors import CalibrationError
from app.calibration.markers import read_marker_csv


def test_headerless_csv_takes_the_first_four_columns(tmp_path: Path) -> None:
    path = tmp_path / "m.csv"
    path.write_text("100,700,-1.5,2.0\n\n1180.5,690,1.5,2.1\n")
    pixels, ground = read_marker_csv(path)
    np.testing.assert_array_equal(pixels, [[100, 700], [1180.5, 690]])
    np.testing.assert_array_equal(ground, [[-1.5, 2.0], [1.5, 2.1]])


@pytest.mark.parametrize("text", ["u,v,x,z\n1,2,3\n", "u,v,x,z\n1,2,three,4\n", ""])
def test_bad_rows_are_refused(tmp_path: Path, text: str) -> None:
    path = tmp_path / "m.csv"
    path.write_text(text)
    with pytest.raises(CalibrationError, match=r"m\.csv"):
        read_marker_csv(path)

"""Per-class statistics (hand-computed numbers), the CSV columns and the plot."""

from __future__ import annotations

import csv
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from app.evaluation.report import (
    CSV_COLUMNS,
    ObjectScores,
    class_statistics,
    draw_false_objects,
    format_table,
    whole_track_heights,
    write_csv,
)

NAN = float("nan")


def _scores() -> ObjectScores:
    """Four cars (one not clean, one missed), one pedestrian, one Misc."""
    n = 6
    return replace(
        ObjectScores.empty(),
        frame=np.array([0, 0, 1, 1, 1, 2]),
        type=("Car", "Car", "Car", "Car", "Pedestrian", "Misc"),
        truncated=np.array([0.0, 0.0, 0.0, 0.5, 0.0, 0.0]),
        occluded=np.array([0, 1, 0, 0, 0, 0]),
        clean=np.array([True, True, True, False, True, True]),
        gt_height_m=np.array([1.5, 1.6, 1.4, 1.5, 1.8, 1.0]),
        gt_distance_m=np.array([10.0, 20.0, 30.0, 5.0, 8.0, 9.0]),
        matched=np.array([True, True, False, True, True, False]),
        iou=np.array([0.9, 0.7, 0.0, 0.8, 0.6, 0.0]),
        label=("car", "truck", "", "car", "person", ""),
        confidence=np.array([0.9, 0.5, NAN, 0.8, 0.7, NAN]),
        # Car errors +0.15 and -0.08; the non-clean car's +1.0 must not count.
        est_height_m=np.array([1.65, 1.52, NAN, 2.5, 1.71, NAN]),
        height_sigma_m=np.full(n, 0.05),
        est_distance_m=np.array([9.5, 19.0, NAN, 5.0, 7.8, NAN]),
        gt_track_id=np.full(n, -1),
        track_id=np.full(n, -1),
        track_height_m=np.full(n, NAN),
    )


def test_class_statistics_hand_computed() -> None:
    rows = {r.name: r for r in class_statistics(_scores())}
    assert list(rows) == ["Car", "Pedestrian", "all"]  # Misc has no family; no clean Van
    car = rows["Car"]
    assert (car.objects, car.matched, car.measured) == (3, 2, 2)
    assert car.recall == pytest.approx(2 / 3)
    assert car.mae_m == pytest.approx((0.15 + 0.08) / 2)
    assert car.mae_pct == pytest.approx((0.15 / 1.5 + 0.08 / 1.6) / 2 * 100)
    assert car.bias_m == pytest.approx(0.035)
    assert car.std_m == pytest.approx(0.115)
    assert (car.min_error_m, car.max_error_m) == pytest.approx((-0.08, 0.15))
    assert car.p90_abs_error_m == pytest.approx(0.08 + 0.9 * 0.07)
    ped = rows["Pedestrian"]
    assert (ped.objects, ped.matched) == (1, 1)
    assert ped.mae_m == pytest.approx(0.09)
    assert rows["all"].objects == 4
    assert rows["all"].mae_m == pytest.approx((0.15 + 0.08 + 0.09) / 3)


def test_track_statistics_use_track_heights() -> None:
    scores = replace(_scores(), track_height_m=np.array([1.55, 1.55, NAN, NAN, 1.8, NAN]))
    car = class_statistics(scores, track=True)[0]
    assert car.measured == 2
    assert car.mae_m == pytest.approx((0.05 + 0.05) / 2)
    assert class_statistics(scores, track=True)[1].mae_m == pytest.approx(0.0)


def test_whole_track_height_is_the_track_height_at_its_last_frame() -> None:
    # Track 7 over frames 0, 1, 2 (rows out of track order), track 3 in frames 0 and 1;
    # the untracked row and the one without a track height stay NaN.
    scores = replace(
        _scores(),
        frame=np.array([0, 0, 1, 1, 2, 2]),
        track_id=np.array([7, 3, 7, 3, 7, -1]),
        track_height_m=np.array([1.9, 1.4, 1.7, NAN, 1.6, 1.0]),
    )
    whole = whole_track_heights(scores).track_height_m
    assert whole[[0, 2, 4]] == pytest.approx([1.6, 1.6, 1.6])
    assert whole[1] == pytest.approx(1.4)  # frame 1 of track 3 had no height: frame 0 is last
    assert np.isnan(whole[3]) and np.isnan(whole[5])


def test_class_with_nothing_measured_has_no_errors() -> None:
    scores = replace(_scores(), matched=np.zeros(6, np.bool_))
    car = class_statistics(scores)[0]
    assert (car.matched, car.measured, car.recall) == (0, 0, 0.0)
    assert np.isnan(car.mae_m)
    assert "-" in format_table([car]).splitlines()[1]


def test_table_has_one_line_per_class_with_recall() -> None:
    text = format_table(class_statistics(_scores()), title="KITTI")
    lines = text.splitlines()
    assert lines[0] == "KITTI"
    assert lines[1].split()[:4] == ["class", "objects", "matched", "recall"]
    assert lines[2].split()[:4] == ["Car", "3", "2", "67%"]
    assert len(lines) == 5


def test_csv_has_every_object_and_the_issue_columns(tmp_path: Path) -> None:
    path = tmp_path / "report.csv"
    write_csv(_scores(), path)
    with path.open() as handle:
        rows = list(csv.DictReader(handle))
    assert tuple(rows[0]) == CSV_COLUMNS
    assert len(rows) == 6  # all labelled objects, clean or not, matched or not
    assert rows[0]["est_height_m"] == "1.6500" and rows[0]["matched"] == "1"
    assert rows[2]["est_height_m"] == "" and rows[2]["matched"] == "0"
    assert rows[3]["truncated"] == "0.5"
    # The table can be recomputed from the file.
    clean = [r for r in rows if float(r["truncated"]) == 0 and int(r["occluded"]) <= 1]
    car_err = [float(r["est_height_m"]) - float(r["gt_height_m"]) for r in clean
               if r["type"] == "Car" and r["est_height_m"]]
    assert np.mean(np.abs(car_err)) == pytest.approx(class_statistics(_scores())[0].mae_m)


def test_tracking_csv_adds_track_columns(tmp_path: Path) -> None:
    path = tmp_path / "track.csv"
    write_csv(_scores(), path, tracking=True)
    header = path.read_text().splitlines()[0].split(",")
    assert header[-3:] == ["gt_track_id", "track_id", "track_height_m"]


def test_concat_keeps_order_and_dtypes() -> None:
    both = ObjectScores.concat([_scores(), _scores()])
    assert len(both) == 12
    assert both.type[6] == "Car" and both.frame.dtype == np.int64
    assert len(ObjectScores.concat([])) == 0


def test_plot_writes_png(tmp_path: Path) -> None:
    from app.evaluation.plot import save_report_plot

    path = tmp_path / "report.png"
    save_report_plot(_scores(), path, title="test")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_false_objects_are_drawn_red_over_green_labelled_boxes() -> None:
    image = np.zeros((120, 200, 3), np.uint8)
    drawn = draw_false_objects(image, np.array([[10.0, 10, 60, 100]]),
                               np.array([[120.0, 30, 180, 110]]), ["car"], np.array([1.52]))
    assert image.sum() == 0  # the frame itself is left alone
    red = (drawn[..., 2] > 200) & (drawn[..., 1] < 60)
    green = (drawn[..., 1] > 150) & (drawn[..., 2] < 60)
    assert red[30:111, 118:183].sum() > 200 and not red[:, :100].any()
    assert green[9:102, 9:62].sum() > 100 and not green[:, 100:].any()

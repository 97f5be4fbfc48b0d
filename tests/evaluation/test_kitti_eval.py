"""End to end on the real KITTI development split (skipped when ../shared/data/kitti is absent)."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest
from support import REPO, make_settings

from app.cli import main
from app.evaluation.kitti import fit_label_plane, flat_plane, read_tracking_labels
from app.evaluation.report import ObjectScores, class_statistics, whole_track_heights
from app.evaluation.runner import object_frames, score_frames, tracking_frames
from app.pipeline.options import EstimateOptions
from app.pipeline.service import MeasureService
from app.pipeline.track import FrameTracker

KITTI = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "kitti"
pytestmark = [
    pytest.mark.kitti,
    pytest.mark.skipif(not (KITTI / "object").is_dir(), reason=f"no KITTI data at {KITTI}"),
]
MOHE = EstimateOptions(method="mohe")
SERVICE = MeasureService(make_settings(REPO / "calibrations"))


def _object_scores(ground: str) -> ObjectScores:
    frames = object_frames(KITTI / "object")
    planes = [
        f.plane_cam0 if ground == "plane" and f.plane_cam0 is not None else flat_plane(1.65)
        for f in frames
    ]
    scored = score_frames(frames, planes, MOHE, service=SERVICE, use_detector=False)
    return ObjectScores.concat([r.scores for r in scored])


def test_labelled_boxes_with_per_frame_plane() -> None:
    rows = {r.name: r for r in class_statistics(_object_scores("plane"))}
    # The README's clean objects of these 10 frames.
    assert {k: rows[k].objects for k in ("Car", "Truck", "Pedestrian", "Cyclist")} == {
        "Car": 17, "Truck": 1, "Pedestrian": 2, "Cyclist": 1,
    }
    assert rows["Car"].recall == 1.0
    assert rows["Car"].mae_m < 0.10
    assert rows["Pedestrian"].mae_m < 0.12


def test_per_frame_plane_beats_a_level_mount() -> None:
    plane = class_statistics(_object_scores("plane"))[-1]
    flat = class_statistics(_object_scores("flat"))[-1]
    assert plane.mae_m < 0.5 * flat.mae_m


def test_cli_writes_csv_with_every_object_and_plot(tmp_path: Path) -> None:
    out, plot = tmp_path / "r.csv", tmp_path / "r.png"
    code = main(["eval", "kitti", str(KITTI / "object"), "--boxes", "gt",
                 "--out", str(out), "--plot", str(plot)])
    assert code == 0
    with out.open() as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 27  # every labelled object of the 10 frames except DontCare regions
    assert plot.read_bytes()[:4] == b"\x89PNG"


@pytest.mark.slow
@pytest.mark.model
def test_detector_tiles_recall_and_error_on_cars_and_pedestrians() -> None:
    from app.evaluation.runner import detector_options

    frames = object_frames(KITTI / "object")
    options = detector_options(EstimateOptions(method="mohe", input_mode="tiles"))
    scores = ObjectScores.concat([r.scores for r in score_frames(
        frames, [f.plane_cam0 for f in frames if f.plane_cam0 is not None], options,
        service=SERVICE, input_mode="tiles",
    )])
    rows = {r.name: r for r in class_statistics(scores, types=("Car", "Pedestrian"))}
    assert rows["all"].recall >= 0.9
    assert rows["Car"].mae_pct <= 5.0
    assert rows["Pedestrian"].mae_m < 0.15


def test_tracking_ids_and_whole_track_heights_on_0001() -> None:
    frames = tracking_frames(KITTI / "tracking", "0001")
    labels = read_tracking_labels(KITTI / "tracking" / "label_02" / "0001.txt").objects()
    # A labels-fitted plane: geometry-only upper bound, labelled boxes only.
    plane = fit_label_plane(labels)
    scores = ObjectScores.concat([r.scores for r in score_frames(
        frames, [plane] * len(frames), MOHE, service=SERVICE, use_detector=False,
        tracker=FrameTracker(),
    )])
    assert len(scores) == 247
    # Most ground-truth tracks keep one tracker id from start to end.
    clean = scores.clean
    stable = [np.unique(scores.track_id[clean & (scores.gt_track_id == g)]).size == 1
              for g in np.unique(scores.gt_track_id[clean])]
    assert np.mean(stable) >= 0.8
    # With a ground that fits the road, the σ-weighted track height meets its
    # target (per-track MAE ≤ 70% of per-frame) even causally, as /stream returns it.
    per_frame = class_statistics(scores, types=("Car",))[-1]
    causal = class_statistics(scores, track=True, types=("Car",))[-1]
    whole = class_statistics(whole_track_heights(scores), track=True, types=("Car",))[-1]
    assert causal.mae_m <= 0.7 * per_frame.mae_m
    assert whole.mae_m <= 0.6 * per_frame.mae_m


def test_labels_ground_is_refused_on_the_detector_path(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["eval", "kitti-tracking", str(KITTI / "tracking"), "--seq", "0001",
                 "--ground", "labels"])
    assert code == 2
    assert "a user does not have" in capsys.readouterr().out


@pytest.mark.model
def test_cli_draws_each_frames_false_objects(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Frame 0: a row of parked bicycles KITTI does not label, measured and counted as false.
    out = tmp_path / "false"
    code = main(["eval", "kitti", str(KITTI / "object"), "--boxes", "detector", "--frames", "1",
                 "--false-objects", str(out)])
    assert code == 0
    text = capsys.readouterr().out
    count = int(text.split("false measured objects per frame: ")[1].split("(")[1].split()[0])
    assert count > 0
    drawn = cv2.imread(str(out / "000000.jpg"))
    frame = cv2.imread(str(KITTI / "object" / "image_2" / "000000.png"))
    assert drawn is not None and drawn.shape == frame.shape
    b, g, r = (drawn[..., k].astype(int) for k in range(3))
    assert ((r > 200) & (g < 60) & (b < 60)).sum() > 100 * count  # the red boxes are there


def test_a_road_sigma_widens_every_height_s_sigma_and_is_checked(
    capsys: pytest.CaptureFixture[str],
) -> None:
    frames = object_frames(KITTI / "object")[:2]
    planes = [f.plane_cam0 if f.plane_cam0 is not None else flat_plane(1.65) for f in frames]

    def sigmas(ground_sigma_m: float) -> np.ndarray:
        scored = score_frames(frames, planes, MOHE, service=SERVICE, use_detector=False,
                              ground_sigma_m=ground_sigma_m)
        return np.concatenate([r.scores.height_sigma_m for r in scored])

    plain, road = sigmas(0.0), sigmas(0.2)
    ok = np.isfinite(plain) & np.isfinite(road)
    assert ok.any() and np.all(road[ok] > plain[ok])
    with pytest.raises(SystemExit):
        main(["eval", "kitti", str(KITTI / "object"), "--ground-sigma", "-1"])
    assert "--ground-sigma: must be a finite number >= 0" in capsys.readouterr().err

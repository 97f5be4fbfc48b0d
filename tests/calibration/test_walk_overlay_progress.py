"""`calibrate walk` with many observations: an overlay that shows them, progress while it fits."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from app.calibration.lens import centred_k
from app.calibration.observations import PointTable, write_points_csv
from app.calibration.overlay import INLIER, OUTLIER
from app.cli import main
from app.geometry.pose import GroundPose
from bench.walk_scenes import Camera, visible_walk

SIZE = (1920, 1080)


def _walk_csv(path: Path, n: int, seed: int = 5) -> Path:
    cam = Camera(SIZE, centred_k(1100.0, SIZE), GroundPose.from_mount(4.0, 18.0, 2.0),
                 4.0, 18.0, 2.0)
    walk = visible_walk(np.random.default_rng(seed), cam, n, 1.78, noise_px=1.5,
                        outlier_share=0.1)
    write_points_csv(path, PointTable(walk.head_px, walk.foot_px, None, None))
    return path


def _share(image: np.ndarray, color: tuple[int, int, int]) -> float:
    return float((np.abs(image.astype(int) - np.array(color)).sum(axis=2) < 30).mean())


def test_overlay_of_920_observations_is_a_sample_not_a_solid_block(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    points = _walk_csv(tmp_path / "walk.csv", 920)
    frame = tmp_path / "frame.png"
    cv2.imwrite(str(frame), np.full((SIZE[1], SIZE[0], 3), 100, np.uint8))
    overlay = tmp_path / "check.png"
    assert main(["calibrate", "walk", str(tmp_path / "cam.json"), str(points), "--height-m",
                 "1.78", "--focal-px", "1100", "--image-size", "1920x1080", "--overlay",
                 str(overlay), "--frame", str(frame), "--quiet"]) == 0
    capsys.readouterr()
    image = cv2.imread(str(overlay))
    assert image is not None
    # The frame still shows through: a sample of segments, not 920 painted over each other.
    lower = image[SIZE[1] // 3:]
    assert _share(lower, INLIER) < 0.08
    assert _share(lower, (100, 100, 100)) > 0.5
    assert _share(image, OUTLIER) > 0  # outliers are still drawn


def test_walk_fitting_the_focal_length_says_what_it_does_on_stderr(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    points = _walk_csv(tmp_path / "walk.csv", 60)
    assert main(["calibrate", "walk", str(tmp_path / "cam.json"), str(points), "--height-m",
                 "1.78", "--image-size", "1920x1080"]) == 0
    err = capsys.readouterr().err
    assert "fitting focal length, lens k1, height, pitch and roll to 60 observations" in err
    assert main(["calibrate", "walk", str(tmp_path / "quiet.json"), str(points),
                 "--height-m", "1.78", "--image-size", "1920x1080", "--quiet"]) == 0
    assert capsys.readouterr().err == ""


def test_a_long_fit_reports_its_evaluations_as_it_goes() -> None:
    from app.calibration.walk import _Progress

    lines: list[str] = []
    report = _Progress(lines.append, every_s=0.0)
    report.say("robust fit from start 1 of 3")
    counted = report.counting(lambda x: x)
    for _ in range(3):
        counted(np.zeros(1))
    assert lines[0].startswith("robust fit from start 1 of 3 (")
    assert lines[-1].startswith("robust fit from start 1 of 3: 3 evaluations (")


def test_check_overlay_outlines_the_region_the_walk_covered(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from app.calibration.overlay import COVERED, covered_mask
    from app.camera.store import load_profile

    points = _walk_csv(tmp_path / "walk.csv", 60)
    frame = tmp_path / "frame.png"
    cv2.imwrite(str(frame), np.full((SIZE[1], SIZE[0], 3), 100, np.uint8))
    profile_path = tmp_path / "cam.json"
    assert main(["calibrate", "walk", str(profile_path), str(points), "--height-m", "1.78",
                 "--focal-px", "1100", "--image-size", "1920x1080", "--quiet"]) == 0
    overlay = tmp_path / "check.png"
    assert main(["calibrate", "check", str(profile_path), str(frame), "--overlay",
                 str(overlay)]) == 0
    capsys.readouterr()
    image = cv2.imread(str(overlay))
    assert image is not None
    assert _share(image, COVERED) > 0.002  # the outline is drawn
    profile = load_profile(profile_path)
    mask = covered_mask(profile.geometry())
    rows, cols = np.nonzero(mask)
    cov = profile.calibration.coverage if profile.calibration else None
    assert cov is not None
    # The region lies around the feet the walk had: inside their box, not above it.
    assert rows.min() >= cov["foot_v_px"][0] - 30 and rows.max() <= cov["foot_v_px"][1] + 30
    assert cols.min() >= cov["foot_u_px"][0] - 30 and cols.max() <= cov["foot_u_px"][1] + 30
    assert 0.05 < mask.mean() < 0.9

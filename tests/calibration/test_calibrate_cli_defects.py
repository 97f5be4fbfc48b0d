"""The calibration CLI as a new user meets it: the inputs they give are taken, mistakes named."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.camera.store import load_profile
from app.cli import main
from app.geometry.pose import GroundPose

K = np.array([[1000.0, 0, 640], [0, 1000.0, 360], [0, 0, 1]])


@pytest.fixture
def intrinsics_json(tmp_path: Path) -> Path:
    path = tmp_path / "k.json"
    path.write_text(json.dumps({
        "image_size": [1280, 720],
        "intrinsics": {"fx": 1000.0, "fy": 1000.0, "cx": 640.0, "cy": 360.0},
    }))
    return path


def test_mount_accepts_an_intrinsics_only_json(tmp_path: Path, intrinsics_json: Path) -> None:
    cam = tmp_path / "cam.json"
    assert main(["calibrate", "mount", str(cam), "--intrinsics", str(intrinsics_json),
                 "--height-m", "2.5", "--pitch-deg", "8"]) == 0
    profile = load_profile(cam)
    assert profile.intrinsics.fx == 1000.0 and profile.distortion.model == "none"


def test_intrinsics_json_without_intrinsics_names_what_is_missing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    k = tmp_path / "k.json"
    k.write_text(json.dumps({"image_size": [1280, 720]}))
    assert main(["calibrate", "mount", str(tmp_path / "c.json"), "--intrinsics", str(k),
                 "--height-m", "2"]) == 2
    assert "missing ['intrinsics']" in capsys.readouterr().err


def test_plane_takes_negative_numbers_in_scientific_notation(
    tmp_path: Path, intrinsics_json: Path
) -> None:
    cam = tmp_path / "cam.json"
    assert main(["calibrate", "plane", str(cam), "--intrinsics", str(intrinsics_json),
                 "-1.85e-02", "-9.99e-01", "-5.36E-04", "1.68e+00"]) == 0
    assert load_profile(cam).ground.plane == [-0.0185, -0.999, -0.000536, 1.68]


def test_roi_takes_negative_coordinates(tmp_path: Path, intrinsics_json: Path) -> None:
    cam = tmp_path / "cam.json"
    assert main(["calibrate", "roi", str(cam), "--intrinsics", str(intrinsics_json),
                 "--mount", "2,5", "-5,719", "-1.5e1,400", "1280,400", "1280,719"]) == 0
    assert load_profile(cam).roi == [(-5.0, 719.0), (-15.0, 400.0), (1280.0, 400.0),
                                     (1280.0, 719.0)]


def test_validation_errors_are_field_and_reason_only(
    tmp_path: Path, intrinsics_json: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["calibrate", "mount", str(tmp_path / "c.json"), "--intrinsics",
                 str(intrinsics_json), "--height-m", "-1", "--pitch-deg", "95"])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert "ground.mount.height_m: Input should be greater than 0" in err
    assert "ground.mount.pitch_deg: Input should be less than 90" in err
    assert "pydantic.dev" not in err and "For further information" not in err
    assert len(err.splitlines()) == 1


def _markers_csv(tmp_path: Path, bad: int, n_side: int = 5) -> Path:
    """Markers seen by a camera 3 m up at pitch 20° (exact pixels), ``bad`` of them with
    their tape measure off by 0.6–1.2 m."""
    pose = GroundPose.from_mount(3.0, 20.0, 0.0)
    gx, gz = np.meshgrid(np.linspace(-2, 2, n_side), np.linspace(5, 11, n_side))
    ground = np.column_stack([gx.ravel(), gz.ravel()])
    px, _ = cv2.projectPoints(pose.ground_to_camera(ground), np.zeros(3), np.zeros(3), K, None)
    px = px.reshape(-1, 2)
    rng = np.random.default_rng(4)
    surveyed = ground.copy()
    for i in rng.choice(len(ground), size=bad, replace=False):
        angle = rng.uniform(0, 2 * np.pi)
        surveyed[i] += rng.uniform(0.6, 1.2) * np.array([np.cos(angle), np.sin(angle)])
    path = tmp_path / "markers.csv"
    rows = [f"{u},{v},{x},{z}" for (u, v), (x, z) in zip(px, surveyed, strict=True)]
    path.write_text("\n".join(["u,v,x,z", *rows]) + "\n")
    return path


def test_markers_refuses_a_poor_fit_without_force(
    tmp_path: Path, intrinsics_json: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    csv = _markers_csv(tmp_path, bad=11)  # 14 of 25 good: 56 % < 60 %
    cam = tmp_path / "m.json"
    args = ["calibrate", "markers", str(cam), str(csv), "--intrinsics", str(intrinsics_json)]
    assert main(args) == 3
    captured = capsys.readouterr()
    assert "WARNING: only" in captured.err and "inliers" in captured.err
    assert "NOT written" in captured.err and "--force" in captured.err
    assert "homography:" in captured.out  # the table to act on is still printed
    assert not cam.exists()
    assert main([*args, "--force"]) == 0
    assert cam.exists()


def test_markers_writes_a_sound_fit_without_a_warning(
    tmp_path: Path, intrinsics_json: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    csv = _markers_csv(tmp_path, bad=2)
    cam = tmp_path / "m.json"
    assert main(["calibrate", "markers", str(cam), str(csv), "--intrinsics",
                 str(intrinsics_json)]) == 0
    assert "WARNING" not in capsys.readouterr().err
    calibration = load_profile(cam).calibration
    assert calibration is not None and calibration.method == "markers"
    sigma = np.sqrt(np.diag(calibration.matrix()))
    assert 0 < sigma[0] < 0.05 and 0 < sigma[1] < 0.5  # 23 markers, exact pixels: tight


def test_markers_with_wrong_intrinsics_disagree_and_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # The markers were seen with f = 1000 px; the profile claims 600 px. A free homography
    # still fits them exactly, but no rigid camera with that K does.
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps({
        "image_size": [1280, 720],
        "intrinsics": {"fx": 600.0, "fy": 600.0, "cx": 640.0, "cy": 360.0},
    }))
    csv = _markers_csv(tmp_path, bad=0)
    assert main(["calibrate", "markers", str(tmp_path / "m.json"), str(csv), "--intrinsics",
                 str(wrong), "--threshold-px", "40"]) == 3
    assert "disagree by up to" in capsys.readouterr().err

"""`mohe calibrate ...` writes profiles that load and measure."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from app.calibration.markers import read_marker_csv
from app.camera.store import load_profile
from app.cli import main
from app.geometry.pose import GroundPose

K = np.array([[1000.0, 0, 640], [0, 1000.0, 360], [0, 0, 1]])
D = np.array([-0.05, 0.01, 0.0, 0.0, 0.0])


@pytest.fixture
def opencv_yaml(tmp_path: Path) -> Path:
    path = tmp_path / "calib.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 1280)
    fs.write("image_height", 720)
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", D.reshape(1, 5))
    fs.release()
    return path


def test_mount_then_roi_then_plane(tmp_path: Path, opencv_yaml: Path) -> None:
    cam = tmp_path / "gate.json"
    assert main(["calibrate", "mount", str(cam), "--intrinsics", str(opencv_yaml),
                 "--height-m", "2.5", "--pitch-deg", "8"]) == 0
    assert main(["calibrate", "roi", str(cam), "0,720", "0,420", "1280,420", "1280,720"]) == 0
    profile = load_profile(cam)
    assert profile.id == "gate" and profile.roi is not None and len(profile.roi) == 4
    assert profile.ground.mount is not None and profile.ground.mount.pitch_deg == 8.0
    assert profile.distortion.model == "plumb_bob"
    assert main(["calibrate", "plane", str(cam), "0", "1", "0", "-2.5"]) == 0
    again = load_profile(cam)
    assert again.ground.plane == [0.0, 1.0, 0.0, -2.5] and again.roi == profile.roi


def test_import_into_new_profile_needs_a_ground(
    tmp_path: Path, opencv_yaml: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cam = tmp_path / "new.json"
    assert main(["calibrate", "import", str(cam), str(opencv_yaml)]) == 2
    assert "--mount" in capsys.readouterr().err and not cam.exists()
    assert main(["calibrate", "import", str(cam), str(opencv_yaml), "--mount", "1.6,2"]) == 0
    profile = load_profile(cam)
    assert profile.intrinsics.fx == 1000.0 and profile.image_size == (1280, 720)
    assert profile.ground.mount is not None and profile.ground.mount.pitch_deg == 2.0


def test_invalid_value_is_reported_with_exit_code_2(
    tmp_path: Path, opencv_yaml: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cam = tmp_path / "c.json"
    code = main(["calibrate", "mount", str(cam), "--intrinsics", str(opencv_yaml),
                 "--height-m", "-1"])
    assert code == 2 and "ground.mount.height_m" in capsys.readouterr().err


def test_markers_csv_fits_and_reports_both(
    tmp_path: Path, opencv_yaml: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pose = GroundPose.from_mount(3.0, 20.0, 0.0)
    gx, gz = np.meshgrid(np.linspace(-2, 2, 4), np.linspace(5, 11, 4))
    ground = np.column_stack([gx.ravel(), gz.ravel()])
    px, _ = cv2.projectPoints(pose.ground_to_camera(ground), np.zeros(3), np.zeros(3), K, D)
    px = px.reshape(-1, 2)
    px[5] += [60, 40]  # a mis-clicked marker
    csv = tmp_path / "markers.csv"
    rows = [f"{z},{x},{v},{u},cone" for (u, v), (x, z) in zip(px, ground, strict=True)]
    csv.write_text("\n".join(["z,x,v,u,note", *rows]) + "\n")
    pixels, xz = read_marker_csv(csv)
    np.testing.assert_allclose(pixels, px)
    np.testing.assert_allclose(xz, ground)
    cam = tmp_path / "m.json"
    assert main(["calibrate", "markers", str(cam), str(csv), "--intrinsics", str(opencv_yaml)]) == 0
    out = capsys.readouterr().out
    assert "homography: 15/16 inliers; pose (PnP): 15/16 inliers" in out
    assert "3.000 m above the ground, pitch 20.00°" in out
    g = load_profile(cam).geometry()
    assert g.default_method == "vertical" and g.pose is not None
    assert g.pose.height_m == pytest.approx(3.0, abs=1e-3)


def test_intrinsics_from_rendered_chessboards(tmp_path: Path) -> None:
    from test_chessboard import PATTERN, SQUARE_M, views, write_images

    paths = write_images(tmp_path, views(10, seed=3))
    cam = tmp_path / "cb.json"
    args = ["calibrate", "intrinsics", str(cam), *map(str, paths), "--pattern", "9x6",
            "--square-m", str(SQUARE_M), "--mount", "1.5", "--quiet"]
    assert PATTERN == (9, 6)
    assert main(args) == 0
    profile = load_profile(cam)
    assert profile.image_size == (800, 600)
    assert profile.intrinsics.fx == pytest.approx(700.0, rel=0.01)

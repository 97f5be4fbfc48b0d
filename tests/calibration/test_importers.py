"""OpenCV FileStorage (YAML, XML) and ROS camera_info imports."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from app.calibration.errors import CalibrationError
from app.calibration.importers import read_intrinsics, read_opencv_storage, read_ros_camera_info

K = np.array([[1184.14502, 0.0, 638.458469], [0.0, 1184.0444, 352.082609], [0.0, 0.0, 1.0]])
D = np.array([0.315766976, -2.21015226, -0.00152525537, 3.42399952e-05, 7.63710136])


def write_opencv(path: Path, K: np.ndarray, D: np.ndarray, size: tuple[int, int] | None) -> None:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    if size is not None:
        fs.write("image_width", size[0])
        fs.write("image_height", size[1])
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", D.reshape(1, -1))
    fs.release()


@pytest.mark.parametrize("suffix", [".yaml", ".xml"])
def test_opencv_storage_round_trip(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"calib{suffix}"
    write_opencv(path, K, D, (1280, 720))
    got = read_intrinsics(path)
    np.testing.assert_array_equal(got.K, K)
    np.testing.assert_array_equal(got.coefficients, D)
    assert got.distortion_model == "plumb_bob" and got.image_size == (1280, 720)


def test_opencv_four_and_eight_coefficients(tmp_path: Path) -> None:
    write_opencv(tmp_path / "four.yaml", K, D[:4], None)
    got = read_opencv_storage(tmp_path / "four.yaml")
    np.testing.assert_array_equal(got.coefficients, [*D[:4], 0.0])
    assert got.image_size is None
    write_opencv(tmp_path / "eight.yaml", K, np.array([*D, 0.0, 0.0, 0.0]), None)
    np.testing.assert_array_equal(read_opencv_storage(tmp_path / "eight.yaml").coefficients, D)
    write_opencv(tmp_path / "rational.yaml", K, np.array([*D, 0.1, 0.0, 0.0]), None)
    with pytest.raises(CalibrationError, match="8 distortion coefficients"):
        read_opencv_storage(tmp_path / "rational.yaml")


def test_ros_calibration_file_form(tmp_path: Path) -> None:
    path = tmp_path / "camera_info.yaml"
    path.write_text(yaml.safe_dump({
        "image_width": 1280, "image_height": 720, "camera_name": "front",
        "camera_matrix": {"rows": 3, "cols": 3, "data": K.ravel().tolist()},
        "distortion_model": "plumb_bob",
        "distortion_coefficients": {"rows": 1, "cols": 5, "data": D.tolist()},
    }))
    got = read_intrinsics(path)
    np.testing.assert_array_equal(got.K, K)
    np.testing.assert_array_equal(got.coefficients, D)
    assert got.image_size == (1280, 720)


def test_ros_message_form_equidistant_is_fisheye(tmp_path: Path) -> None:
    path = tmp_path / "info.yaml"
    fisheye = [0.01, -0.002, 0.0003, 1e-05]
    path.write_text(yaml.safe_dump({"width": 640, "height": 480, "K": K.ravel().tolist(),
                                    "D": fisheye, "distortion_model": "equidistant"}))
    got = read_ros_camera_info(path)
    assert got.distortion_model == "fisheye" and got.image_size == (640, 480)
    np.testing.assert_array_equal(got.coefficients, fisheye)


def test_zero_distortion_is_none_and_bad_files_are_refused(tmp_path: Path) -> None:
    write_opencv(tmp_path / "pinhole.yaml", K, np.zeros(5), (1242, 375))
    assert read_intrinsics(tmp_path / "pinhole.yaml").distortion_model == "none"
    (tmp_path / "bad.yaml").write_text("camera_matrix: {data: [1, 2, 3]}\n")
    with pytest.raises(CalibrationError, match="9-value camera_matrix"):
        read_intrinsics(tmp_path / "bad.yaml")

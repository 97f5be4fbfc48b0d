"""KITTI readers on tiny synthetic files in the real formats."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.evaluation.kitti import (
    KittiFormatError,
    plane_in_cam2,
    png_size,
    read_calib,
    read_object_labels,
    read_plane,
    read_tracking_labels,
)

FX, CX, CY = 700.0, 600.0, 180.0
T_CAM2 = np.array([0.06, -0.002, 0.005])


def _p2() -> np.ndarray:
    K = np.array([[FX, 0, CX], [0, FX, CY], [0, 0, 1.0]])
    return np.concatenate([K, (K @ T_CAM2)[:, None]], axis=1)


def _row(values: np.ndarray) -> str:
    return " ".join(f"{v:.12e}" for v in values.reshape(-1))


def test_object_calib_gives_k_and_camera2_offset(tmp_path: Path) -> None:
    path = tmp_path / "000000.txt"
    path.write_text(
        f"P0: {_row(np.eye(3, 4))}\nP2: {_row(_p2())}\n"
        f"R0_rect: {_row(np.eye(3))}\nTr_velo_to_cam: {_row(np.eye(3, 4))}\n\n"
    )
    calib = read_calib(path)
    np.testing.assert_allclose(calib.intrinsics, np.array([[FX, 0, CX], [0, FX, CY], [0, 0, 1]]))
    np.testing.assert_allclose(calib.cam2_offset_m, T_CAM2, atol=1e-12)


def test_tracking_calib_keys_without_colon_parse(tmp_path: Path) -> None:
    path = tmp_path / "0001.txt"
    path.write_text(
        f"P2: {_row(_p2())}  \nR_rect {_row(np.eye(3))}  \nTr_velo_cam {_row(np.eye(3, 4))}  \n"
    )
    np.testing.assert_allclose(read_calib(path).cam2_offset_m, T_CAM2, atol=1e-12)


@pytest.mark.parametrize(
    ("text", "message"),
    [("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n", "no P2"), ("P2: 1 2 3\n", "12 values"),
     ("P2: 1 x 3\n", "non-numeric")],
)
def test_bad_calib_names_the_problem(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "c.txt"
    path.write_text(text)
    with pytest.raises(KittiFormatError, match=message):
        read_calib(path)


def test_object_labels_parse_fields_and_clean_rule(tmp_path: Path) -> None:
    path = tmp_path / "000007.txt"
    path.write_text(
        "Car 0.00 0 1.85 387.63 181.54 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57\n"
        "Pedestrian 0.00 1 0.2 10 20 30 80 1.80 0.6 0.8 3.0 1.6 12.0 0.1\n"
        "Car 0.34 0 0 0 0 50 40 1.5 1.6 4.0 -1.0 1.7 8.0 0.0\n"
        "Cyclist 0.00 2 0 0 0 10 10 1.7 0.6 1.8 1.0 1.7 20.0 0.0\n"
        "DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10\n"
    )
    labels = read_object_labels(path)
    assert len(labels) == 5
    assert labels.type[:2] == ("Car", "Pedestrian")
    np.testing.assert_array_equal(labels.frame, 7)
    np.testing.assert_allclose(labels.box_xyxy[0], [387.63, 181.54, 423.81, 203.12])
    np.testing.assert_allclose(labels.height_m[:2], [1.67, 1.80])
    np.testing.assert_allclose(labels.location_m[1], [3.0, 1.6, 12.0])
    # truncated 0.34 and occluded 2 are not clean; DontCare (-1, -1) is filtered by objects().
    np.testing.assert_array_equal(labels.clean[:4], [True, True, False, False])
    assert labels.objects().type == ("Car", "Pedestrian", "Car", "Cyclist")
    # Depth from camera 2, which sits 5 mm ahead of camera 0 in this calibration.
    np.testing.assert_allclose(labels.distance_m(T_CAM2)[:2], [58.495, 12.005], rtol=1e-12)


def test_short_label_line_is_an_error_with_line_number(tmp_path: Path) -> None:
    path = tmp_path / "000000.txt"
    path.write_text("Car 0 0 0 1 2 3 4\n")
    with pytest.raises(KittiFormatError, match=r"000000.txt:1: .*15 fields"):
        read_object_labels(path)


def test_tracking_labels_carry_frame_track_and_integer_truncation(tmp_path: Path) -> None:
    path = tmp_path / "0001.txt"
    path.write_text(
        "0 -1 DontCare -1 -1 -10 356.4 195.8 374.1 216.6 -1000 -1000 -1000 -10 -1 -1 -1\n"
        "0 3 Car 0 1 -1.7 300 170 400 230 1.50 1.60 3.9 -4.0 1.6 20.0 -1.6\n"
        "1 3 Car 1 0 -1.7 290 170 395 232 1.50 1.60 3.9 -4.1 1.6 19.5 -1.6\n"
        "2 5 Van 2 0 -1.7 0 160 90 240 2.10 1.90 5.0 -9.0 1.6 9.0 -1.6\n"
    )
    labels = read_tracking_labels(path).objects()
    np.testing.assert_array_equal(labels.frame, [0, 1, 2])
    np.testing.assert_array_equal(labels.track_id, [3, 3, 5])
    # Tracking truncation is a level 0/1/2: only level 0 is clean.
    np.testing.assert_array_equal(labels.clean, [True, False, False])
    assert labels.in_frame(1).type == ("Car",)
    np.testing.assert_allclose(labels.in_frame(1).box_xyxy, [[290, 170, 395, 232]])


def test_plane_reader_skips_header_and_orients_normal_up(tmp_path: Path) -> None:
    path = tmp_path / "000000.txt"
    # Written with the opposite sign and scaled by 2: still the same road 1.68 m below.
    path.write_text("# Matrix\nWIDTH 4\nHEIGHT 1\n0.0141 1.9995 0.0396 -3.3607 \n")
    plane = read_plane(path)
    assert plane[1] < 0
    np.testing.assert_allclose(np.linalg.norm(plane[:3]), 1.0)
    np.testing.assert_allclose(plane[3], 3.3607 / np.linalg.norm([0.0141, 1.9995, 0.0396]))


def test_plane_moves_into_camera2_frame() -> None:
    plane = np.array([0.0, -1.0, 0.0, 1.65])
    t = np.array([0.06, 0.1, 0.0])
    moved = plane_in_cam2(plane, t)
    # A road point in camera 0 (x, 1.65, z) is (x + 0.06, 1.75, z) in camera 2.
    point_cam2 = np.array([1.0 + 0.06, 1.65 + 0.1, 10.0])
    assert moved[:3] @ point_cam2 + moved[3] == pytest.approx(0.0)
    assert moved[3] == pytest.approx(1.75)


def test_plane_without_four_numbers_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "p.txt"
    path.write_text("# Matrix\nWIDTH 4\n")
    with pytest.raises(KittiFormatError, match="a b c d"):
        read_plane(path)


def test_png_size_reads_header(tmp_path: Path) -> None:
    import cv2

    path = tmp_path / "000000.png"
    cv2.imwrite(str(path), np.zeros((375, 1242, 3), np.uint8))
    assert png_size(path) == (1242, 375)
    (tmp_path / "x.png").write_bytes(b"not a png at all, surely not")
    with pytest.raises(KittiFormatError, match="not a PNG"):
        png_size(tmp_path / "x.png")

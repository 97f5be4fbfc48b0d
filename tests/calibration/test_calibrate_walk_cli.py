"""`mohe calibrate walk|auto|check`, `--overlay` and intrinsics from a field of view."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scenes import render_person, scene_profile
from support import KITTI, REPO

from app.calibration.lens import centred_k, focal_px_from_hfov, focal_px_from_mm
from app.calibration.observations import PointTable, read_points_csv, write_points_csv
from app.camera.store import load_profile, save_profile
from app.cli import main
from app.geometry.pose import GroundPose
from bench.walk_scenes import Camera, visible_walk

SIZE = (1920, 1080)
MODEL = REPO / "models" / "nanodet-m" / "nanodet-m.onnx"


@pytest.fixture
def walk_csv(tmp_path: Path) -> Path:
    """25 views of a 1.78 m walker (20 % outliers) by a camera 4 m up, pitch 18°, roll 2°,
    f = 1100 px; raw pixels in a CSV as a user would export them."""
    cam = Camera(SIZE, centred_k(1100.0, SIZE), GroundPose.from_mount(4.0, 18.0, 2.0),
                 4.0, 18.0, 2.0)
    walk = visible_walk(np.random.default_rng(3), cam, 25, 1.78, noise_px=1.5,
                        outlier_share=0.2)
    path = tmp_path / "walk.csv"
    write_points_csv(path, PointTable(walk.head_px, walk.foot_px, None, None))
    return path


def test_lens_formulas() -> None:
    assert focal_px_from_hfov(90.0, 1920) == pytest.approx(960.0)
    assert focal_px_from_mm(4.0, 6.4, 1920) == pytest.approx(1200.0)
    with pytest.raises(ValueError, match="--hfov-deg"):
        focal_px_from_hfov(180.0, 1920)


def test_walk_fits_focal_and_mount_and_draws_the_overlay(
    tmp_path: Path, walk_csv: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cam = tmp_path / "gate.json"
    frame = tmp_path / "frame.png"
    cv2.imwrite(str(frame), np.full((SIZE[1], SIZE[0], 3), 100, np.uint8))
    overlay = tmp_path / "check.png"
    assert main(["calibrate", "walk", str(cam), str(walk_csv), "--height-m", "1.78",
                 "--image-size", "1920x1080", "--overlay", str(overlay),
                 "--frame", str(frame)]) == 0
    out = capsys.readouterr().out
    assert "camera height" in out and "±" in out and "inliers       20/25" in out
    assert "verdict       well determined" in out
    profile = load_profile(cam)
    mount = profile.ground.mount
    assert mount is not None
    assert mount.height_m == pytest.approx(4.0, rel=0.02)
    assert mount.pitch_deg == pytest.approx(18.0, abs=0.5)
    assert profile.intrinsics.fx == pytest.approx(1100.0, rel=0.03)
    assert profile.calibration is not None and profile.calibration.method == "walk"
    assert profile.calibration.parameters[-2:] == ["focal_px", "k1"]  # jointly
    assert profile.calibration.inliers == 20 and profile.calibration.observations == 25
    image = cv2.imread(str(overlay))
    assert image.shape == (SIZE[1], SIZE[0], 3)
    # Green grid and observation lines, red outliers and the yellow horizon are drawn.
    b, g, r = (image[..., i].astype(int) for i in range(3))
    assert ((g > 180) & (r < 120) & (b < 120)).sum() > 5000
    assert ((r > 200) & (g < 80) & (b < 80)).sum() > 50
    assert ((r > 200) & (g > 180) & (b < 60)).sum() > 200


def test_walk_keeps_the_rest_of_an_existing_profile(tmp_path: Path, walk_csv: Path) -> None:
    cam = tmp_path / "gate.json"
    assert main(["calibrate", "import", str(cam), "--focal-px", "1100", "--image-size",
                 "1920x1080", "--mount", "3"]) == 0
    assert main(["calibrate", "roi", str(cam), "0,1079", "0,500", "1919,500", "1919,1079"]) == 0
    assert main(["calibrate", "walk", str(cam), str(walk_csv), "--height-m", "1.78"]) == 0
    profile = load_profile(cam)
    assert profile.roi is not None and len(profile.roi) == 4
    assert profile.intrinsics.fx == 1100.0  # given, not refitted
    assert profile.ground.mount is not None
    assert profile.ground.mount.height_m == pytest.approx(4.0, rel=0.02)
    # f given; the lens k1 fitted (the profile has no distortion), jointly with the mount.
    assert profile.calibration is not None
    assert profile.calibration.parameters == ["height_m", "pitch_deg", "roll_deg", "k1"]
    # A mount typed in afterwards is no longer what the walk measured: its σ goes.
    assert main(["calibrate", "mount", str(cam), "--height-m", "4.2", "--pitch-deg", "18"]) == 0
    assert load_profile(cam).calibration is None


def test_walk_refusal_is_one_actionable_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    points = tmp_path / "few.csv"
    points.write_text("head_u,head_v,foot_u,foot_v\n900,300,905,600\n1000,320,1004,640\n")
    code = main(["calibrate", "walk", str(tmp_path / "c.json"), str(points), "--height-m",
                 "1.8", "--image-size", "1920x1080"])
    err = capsys.readouterr().err
    assert code == 2 and "need at least 5" in err and "Traceback" not in err
    assert not (tmp_path / "c.json").exists()


def test_points_csv_errors_name_row_and_column(tmp_path: Path) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("foot_u,foot_v,head_u,head_v,height_m\n1,2,3,4,1.7\n1,2,x,4,1.7\n")
    with pytest.raises(ValueError, match=r"row 3, column head_u: 'x' is not a number"):
        read_points_csv(bad)
    bad.write_text("u,v\n1,2\n")
    with pytest.raises(ValueError, match=r"lacks \['head_u'"):
        read_points_csv(bad)


def test_import_builds_k_from_a_field_of_view_or_a_lens(tmp_path: Path) -> None:
    cam = tmp_path / "fov.json"
    assert main(["calibrate", "import", str(cam), "--hfov-deg", "90", "--image-size",
                 "1920x1080", "--mount", "3,10"]) == 0
    intr = load_profile(cam).intrinsics
    assert (intr.fx, intr.fy, intr.cx, intr.cy) == pytest.approx((960.0, 960.0, 959.5, 539.5))
    lens = tmp_path / "lens.json"
    assert main(["calibrate", "mount", str(lens), "--focal-mm", "4", "--sensor-width-mm",
                 "6.4", "--image-size", "1920x1080", "--height-m", "3"]) == 0
    assert load_profile(lens).intrinsics.fx == pytest.approx(1200.0)


def test_check_draws_a_profile_and_measures_given_points(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    profile = scene_profile(pitch_deg=6.0)
    cam = tmp_path / "scene.json"
    save_profile(profile, cam)
    frame = render_person(profile, distance_m=6.0, height_m=1.75)
    cv2.imwrite(str(tmp_path / "f.png"), frame)
    geo = profile.geometry()
    assert geo.pose is not None
    foot_cam = geo.pose.ground_to_camera(np.array([[0.0, 6.0]]))[0]
    head_cam = foot_cam + 1.75 * geo.pose.up
    foot = (geo.K @ foot_cam)[:2] / foot_cam[2]
    head = (geo.K @ head_cam)[:2] / head_cam[2]
    points = tmp_path / "p.csv"
    points.write_text(f"head_u,head_v,foot_u,foot_v\n{head[0]},{head[1]},{foot[0]},{foot[1]}\n")
    out_png = tmp_path / "check.png"
    assert main(["calibrate", "check", str(cam), str(tmp_path / "f.png"), "--overlay",
                 str(out_png), "--points", str(points)]) == 0
    assert "row 2: 1.750 m" in capsys.readouterr().out
    drawn = cv2.imread(str(out_png))
    assert drawn.shape == frame.shape and np.abs(drawn.astype(int) - frame).sum() > 0


@pytest.mark.slow
@pytest.mark.model
@pytest.mark.skipif(not MODEL.is_file(), reason="no embedded model (make model)")
def test_auto_calibrates_from_rendered_frames_of_a_known_person(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    truth = scene_profile(pitch_deg=8.0)
    frames = tmp_path / "frames"
    frames.mkdir()
    spots = [(d, x) for d in (4.0, 6.0, 9.0, 13.0) for x in (-1.5, 0.5, 2.0)]
    for i, (distance, lateral) in enumerate(spots):
        image = render_person(truth, distance_m=distance, height_m=1.75, lateral_m=lateral)
        cv2.imwrite(str(frames / f"{i:03d}.png"), image)
    start = truth.model_dump(mode="json", exclude_none=True)
    start["ground"] = {"mount": {"height_m": 3.0, "pitch_deg": 0.0, "roll_deg": 0.0}}
    cam = tmp_path / "scene.json"
    cam.write_text(json.dumps(start))
    # The astronaut cut-out is a half-length portrait: wider than a standing person.
    assert main(["calibrate", "auto", str(cam), str(frames), "--height-m", "1.75",
                 "--min-aspect", "1.0", "--model", str(MODEL), "--quiet",
                 "--save-points", str(tmp_path / "used.csv")]) == 0
    out = capsys.readouterr().out
    assert "12 frames" in out
    mount = load_profile(cam).ground.mount
    assert mount is not None
    assert mount.height_m == pytest.approx(1.5, rel=0.05)
    assert mount.pitch_deg == pytest.approx(8.0, abs=1.0)
    assert len(read_points_csv(tmp_path / "used.csv")) >= 10


@pytest.mark.slow
@pytest.mark.kitti
@pytest.mark.model
@pytest.mark.skipif(not (KITTI / "tracking").is_dir() or not MODEL.is_file(),
                    reason="needs ../shared/data/kitti and the embedded model")
def test_auto_on_kitti_tracking_finds_the_rig_from_cars(tmp_path: Path) -> None:
    cam = tmp_path / "kitti.json"
    assert main(["calibrate", "auto", str(cam), str(KITTI / "tracking" / "image_02" / "0001"),
                 "--classes", "car", "--intrinsics", str(REPO / "calibrations" / "kitti.json"),
                 "--model", str(MODEL), "--quiet"]) == 0
    mount = load_profile(cam).ground.mount
    assert mount is not None
    # The rig is 1.65 m up; the mean of the object split's road planes has pitch −0.15°.
    assert mount.height_m == pytest.approx(1.65, rel=0.05)
    assert abs(mount.pitch_deg - (-0.15)) < 1.0

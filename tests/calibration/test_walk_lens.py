"""The walk fit's lens: straight edges of a frame constrain k1; `mohe calibrate walk` takes
a chessboard's intrinsics as they are and writes the fitted noise, lens and coverage."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from support import REPO

from app.calibration.lens import centred_k
from app.calibration.lines import find_straight_edges
from app.calibration.observations import PointTable, write_points_csv
from app.calibration.walk import fit_walk, radial_distort
from app.camera.store import load_profile
from app.cli import main
from app.geometry.camera import distort_points
from app.geometry.pose import GroundPose
from bench.walk_scenes import Camera, visible_walk

SIZE = (1920, 1080)
CENTRE = (0.5 * (SIZE[0] - 1), 0.5 * (SIZE[1] - 1))
RADIUS = 0.5 * float(np.hypot(*SIZE))


def edge_straightness_px(chain: np.ndarray) -> float:
    """RMS distance, px, of a chain's points from the best line through them."""
    centred = chain - chain.mean(axis=0)
    normal = np.linalg.svd(centred, full_matrices=False)[2][-1]
    return float(np.sqrt(np.mean((centred @ normal) ** 2)))


def barrel_frame(kappa: float) -> np.ndarray:
    """A grey frame with dark straight bars of a scene (a kerb, a door frame, floor lines),
    seen through a lens of coefficient κ."""
    frame = np.full((SIZE[1], SIZE[0], 3), 170, np.uint8)
    bars = [((100, 700), (1800, 760)), ((150, 950), (1750, 1000)), ((300, 200), (320, 900)),
            ((1600, 150), (1650, 950)), ((200, 420), (1700, 380))]
    for (u0, v0), (u1, v1) in bars:
        t = np.linspace(0.0, 1.0, 400)[:, None]
        line = np.array([u0, v0]) * (1 - t) + np.array([u1, v1]) * t
        curve = radial_distort(line, CENTRE, RADIUS, kappa)
        cv2.polylines(frame, [np.round(curve).astype(np.int32).reshape(-1, 1, 2)], False,
                      (40, 40, 40), 9, cv2.LINE_AA)
    return frame


def test_straight_edges_of_a_barrel_lens_bow_and_are_found() -> None:
    chains = find_straight_edges(barrel_frame(-0.10))
    assert len(chains) >= 5
    assert all(len(c) >= 10 for c in chains)
    # Through the lens they bow: undistorted with the true κ they straighten.
    from app.calibration.walk import radial_undistort

    bowed = np.median([edge_straightness_px(c) for c in chains])
    straight = np.median([edge_straightness_px(radial_undistort(c, CENTRE, RADIUS, -0.10))
                          for c in chains])
    assert straight < 0.5 * bowed
    assert find_straight_edges(np.full((480, 640, 3), 128, np.uint8)) == []


def test_straight_edges_pin_down_k1_of_a_short_walk() -> None:
    kappa = -0.10
    cam = Camera(SIZE, centred_k(1000.0, SIZE), GroundPose.from_mount(4.0, 20.0, 0.5), 4.0,
                 20.0, 0.5, kappa=kappa)
    walk = visible_walk(np.random.default_rng(6), cam, 12, 1.75, noise_px=1.0)
    lines = find_straight_edges(barrel_frame(kappa))
    with_lines = fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.75, focal_px=1000.0,
                          fit_k1=True, lines=lines)
    alone = fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.75, focal_px=1000.0,
                     fit_k1=True)
    assert with_lines.lines_used >= 3
    assert with_lines.k1 is not None and alone.k1 is not None
    assert abs(with_lines.k1 - cam.k1) < 0.02
    assert with_lines.k1_sigma is not None and alone.k1_sigma is not None
    assert with_lines.k1_sigma < 0.5 * alone.k1_sigma


def paper_walk_csv(tmp_path: Path) -> tuple[Path, Path]:
    """The paper's chessboard intrinsics (fx != fy, plumb bob) and a walk through them."""
    data = json.loads((REPO / "calibrations" / "mohe-paper-00.json").read_text())
    intr = {k: data[k] for k in ("image_size", "intrinsics", "distortion")}
    path = tmp_path / "paper-intrinsics.json"
    path.write_text(json.dumps(intr))
    i = data["intrinsics"]
    K = np.array([[i["fx"], 0.0, i["cx"]], [0.0, i["fy"], i["cy"]], [0.0, 0.0, 1.0]])
    size = (int(data["image_size"][0]), int(data["image_size"][1]))
    cam = Camera(size, K, GroundPose.from_mount(3.2, 16.0, 0.8), 3.2, 16.0, 0.8)
    rng = np.random.default_rng(14)
    walk = visible_walk(rng, cam, 80, 1.76, noise_px=0.0)
    coeff = np.array(data["distortion"]["coefficients"], dtype=np.float64)
    model = data["distortion"]["model"]
    head = distort_points(walk.head_px, K, model, coeff)
    foot = distort_points(walk.foot_px, K, model, coeff)
    # The chessboard's polynomial holds inside the frame only: rows seen there.
    inside = ((np.concatenate([head, foot], axis=1) >= 0).all(axis=1)
              & (head[:, 0] < size[0]) & (foot[:, 0] < size[0]) & (foot[:, 1] < size[1]))
    head = head[inside][:30] + rng.normal(0, 1, (30, 2))
    foot = foot[inside][:30] + rng.normal(0, 1, (30, 2))
    csv = tmp_path / "walk.csv"
    write_points_csv(csv, PointTable(head, foot, None, None))
    return path, csv


def test_chessboard_intrinsics_are_taken_as_given(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    intrinsics, csv = paper_walk_csv(tmp_path)
    cam = tmp_path / "paper.json"
    assert main(["calibrate", "walk", str(cam), str(csv), "--height-m", "1.76",
                 "--intrinsics", str(intrinsics)]) == 0
    out = capsys.readouterr().out
    assert "(given)" in out and "square pixels" not in out
    profile = load_profile(cam)
    assert profile.intrinsics.fx != profile.intrinsics.fy
    mount = profile.ground.mount
    assert mount is not None and mount.height_m == pytest.approx(3.2, rel=0.03)
    # The fitted noise, not the default 1.0 px, and what the walk covered.
    assert profile.sigma_px != 1.0 and 0.5 < profile.sigma_px < 2.0
    c = profile.calibration
    assert c is not None and c.coverage is not None and c.posture_sigma_m is not None
    assert c.coverage["depth_m"][0] < c.coverage["depth_m"][1]


def test_walk_without_a_lens_writes_its_fitted_k1(tmp_path: Path) -> None:
    cam = Camera(SIZE, centred_k(1100.0, SIZE), GroundPose.from_mount(4.0, 22.0, 1.0), 4.0,
                 22.0, 1.0, kappa=-0.08)
    walk = visible_walk(np.random.default_rng(2), cam, 40, 1.78, noise_px=1.0)
    csv = tmp_path / "walk.csv"
    write_points_csv(csv, PointTable(walk.head_px, walk.foot_px, None, None))
    out = tmp_path / "cam.json"
    assert main(["calibrate", "walk", str(out), str(csv), "--height-m", "1.78",
                 "--image-size", "1920x1080"]) == 0
    profile = load_profile(out)
    assert profile.distortion.model == "plumb_bob"
    assert profile.distortion.coefficients[0] == pytest.approx(cam.k1, abs=0.04)


def test_a_wrong_image_size_is_refused(tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    cam = Camera(SIZE, centred_k(1100.0, SIZE), GroundPose.from_mount(4.0, 18.0, 1.0), 4.0,
                 18.0, 1.0)
    walk = visible_walk(np.random.default_rng(2), cam, 20, 1.78, noise_px=1.0)
    csv = tmp_path / "walk.csv"
    write_points_csv(csv, PointTable(walk.head_px, walk.foot_px, None, None))
    code = main(["calibrate", "walk", str(tmp_path / "c.json"), str(csv), "--height-m",
                 "1.78", "--image-size", "1280x720"])
    assert code != 0
    assert "--image-size" in capsys.readouterr().err


def test_collected_observations_are_fitted_through_the_full_camera_matrix(
    tmp_path: Path,
) -> None:
    # `calibrate auto` and a calibration session fit what they collected through the
    # profile's own K (fx != fy) and lens, not a square-pixel stand-in.
    from app.calibration.auto import AutoOptions, Collected, fit_collected, profile_camera
    from app.camera.profile import CameraProfile

    intrinsics, csv = paper_walk_csv(tmp_path)
    from app.calibration.observations import read_points_csv

    table = read_points_csv(csv)
    data = json.loads(intrinsics.read_text())
    profile = CameraProfile.model_validate(
        {**data, "id": "paper", "ground": {"mount": {"height_m": 3.0, "pitch_deg": 10.0,
                                                     "roll_deg": 0.0}}})
    K, distortion = profile_camera(profile)
    assert K[0, 0] != K[1, 1] and distortion[0] != "none"
    n = len(table.head_px)
    found = Collected(head_px=table.head_px, foot_px=table.foot_px, label=["person"] * n,
                      track=[f"person:{i}" for i in range(n)], frame=list(range(n)),
                      weight=np.ones(n), frames=n, boxes=n,
                      image_size=profile.image_size)
    fit = fit_collected(found, AutoOptions(), image_size=profile.image_size, K=K,
                        distortion=distortion, height_m=1.76)
    assert not fit.focal_fitted and fit.k1 is None
    np.testing.assert_allclose(fit.K, K)
    assert fit.height_m == pytest.approx(3.2, rel=0.03)
    assert fit.pitch_deg == pytest.approx(16.0, abs=0.5)


def test_k1_fitted_through_a_camera_matrix_with_unequal_focal_lengths_is_opencvs() -> None:
    # A D1 camera (720x480, non-square pixels: fy = 1.1 fx), principal point off-centre,
    # its lens OpenCV's k1 = -0.25 through that K; K given, k1 fitted.
    from app.calibration.walk import fit_geometry
    from app.geometry.camera import undistort_points
    from app.geometry.henet import estimate_heights_from_points
    from app.geometry.uncertainty import mount_geometry

    size = (720, 480)
    K = np.array([[560.0, 0.0, 371.0], [0.0, 616.0, 228.0], [0.0, 0.0, 1.0]])
    lens = np.array([-0.25, 0.0, 0.0, 0.0, 0.0])
    pose = GroundPose.from_mount(3.5, 20.0, 1.0)
    cam = Camera(size, K, pose, 3.5, 20.0, 1.0)
    rng = np.random.default_rng(4)
    walk = visible_walk(rng, cam, 80, 1.76, noise_px=0.0, min_height_px=15.0)
    head = distort_points(walk.head_px, K, "plumb_bob", lens) + rng.normal(0, 0.3, (80, 2))
    foot = distort_points(walk.foot_px, K, "plumb_bob", lens) + rng.normal(0, 0.3, (80, 2))
    fit = fit_walk(head, foot, size, height_m=1.76, K=K, fit_k1=True)
    assert fit.k1 is not None and fit.k1_sigma is not None
    assert abs(fit.k1 - lens[0]) < max(3 * fit.k1_sigma, 0.01)
    assert fit.height_m == pytest.approx(3.5, rel=0.01)
    # The profile's lens (plumb_bob through the same K) measures another person right,
    # in the corner of the image too.
    geometry = fit_geometry(fit, size)
    other = visible_walk(np.random.default_rng(9), cam, 40, 1.62, noise_px=0.0,
                         min_height_px=15.0)
    raw_head = distort_points(other.head_px, K, "plumb_bob", lens)
    raw_foot = distort_points(other.foot_px, K, "plumb_bob", lens)
    heads = undistort_points(raw_head, geometry.K, "plumb_bob", geometry.distortion)
    feet = undistort_points(raw_foot, geometry.K, "plumb_bob", geometry.distortion)
    measured = estimate_heights_from_points(feet, heads, mount_geometry(size, fit.K, fit.pose),
                                            method="vertical", sigma_px=0.0).height_m
    assert np.max(np.abs(measured / 1.62 - 1.0)) < 0.01


def test_plumb_edges_of_the_frame_pin_down_the_camera_of_a_short_walk() -> None:
    # A narrow lens 7 m up: a 14-row walk alone leaves the pitch, so the camera height,
    # loose; the frame's building corners and poles point at the vertical vanishing point.
    from bench.walk_scenes import scene_edges

    f = 2200.0
    cam = Camera(SIZE, centred_k(f, SIZE), GroundPose.from_mount(7.0, 14.0, 2.0), 7.0, 14.0,
                 2.0, kappa=-0.03)
    alone_err, edges_err, alone_sigma, edges_sigma = [], [], [], []
    for seed in range(12):
        walk = visible_walk(np.random.default_rng(seed), cam, 14, 1.76, noise_px=1.5,
                            posture_m=0.017)
        edges = scene_edges(np.random.default_rng(100 + seed), cam, plumb=4, ground=3)
        alone = fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.76, focal_px=f,
                         fit_k1=True, sigma_px=1.5)
        framed = fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.76, focal_px=f,
                          fit_k1=True, sigma_px=1.5, lines=edges)
        # The four plumb edges are taken as such; the lines on the ground are not.
        assert framed.plumb_edges_used == 4
        alone_err.append(abs(alone.height_m / 7.0 - 1.0))
        edges_err.append(abs(framed.height_m / 7.0 - 1.0))
        alone_sigma.append(alone.sigma["height_m"])
        edges_sigma.append(framed.sigma["height_m"])
    assert max(edges_err) < 0.02 < max(alone_err)
    assert np.mean(edges_err) < 0.8 * np.mean(alone_err)
    assert np.median(edges_sigma) < 0.75 * np.median(alone_sigma)


def test_plumb_edges_count_through_a_given_lens() -> None:
    # Chessboard intrinsics with their distortion: the frame's edges are raw pixels, bowed
    # by that lens; undistorted through it, the plumb ones still tie the pitch.
    from bench.walk_scenes import scene_edges

    K = np.array([[2100.0, 0.0, 955.0], [0.0, 2098.0, 541.0], [0.0, 0.0, 1.0]])
    lens = np.array([-0.3, 0.1, 0.0, 0.0, 0.0])
    cam = Camera(SIZE, K, GroundPose.from_mount(6.0, 13.0, 1.0), 6.0, 13.0, 1.0)
    walk = visible_walk(np.random.default_rng(3), cam, 14, 1.76, noise_px=0.0,
                        posture_m=0.017)
    rng = np.random.default_rng(5)
    head = distort_points(walk.head_px, K, "plumb_bob", lens) + rng.normal(0, 1.5, (14, 2))
    foot = distort_points(walk.foot_px, K, "plumb_bob", lens) + rng.normal(0, 1.5, (14, 2))
    edges = [distort_points(e, K, "plumb_bob", lens)
             for e in scene_edges(np.random.default_rng(7), cam, plumb=4, ground=2,
                                  noise_px=0.5)]
    given = ("plumb_bob", lens.tolist())
    alone = fit_walk(head, foot, SIZE, height_m=1.76, K=K, distortion=given, sigma_px=1.5)
    framed = fit_walk(head, foot, SIZE, height_m=1.76, K=K, distortion=given, sigma_px=1.5,
                      lines=edges)
    assert framed.plumb_edges_used == 4 and framed.k1 is None
    assert framed.sigma["pitch_deg"] < 0.7 * alone.sigma["pitch_deg"]
    assert abs(framed.pitch_deg - 13.0) < 2 * framed.sigma["pitch_deg"] + 0.02

"""HE-Net on exact synthetic projections, the paper's equations, failures and the empty case."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from geometry_synthetic import make_geometry, random_scene
from hypothesis import given, settings
from hypothesis import strategies as st

from app.camera.store import load_profile
from app.geometry.camera import CameraGeometry
from app.geometry.henet import (
    REASONS,
    estimate_heights,
    estimate_heights_from_points,
)
from app.geometry.pose import GroundPose

CALIBRATIONS = Path(__file__).resolve().parents[2] / "calibrations"
CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


def paper_per_box(foot: np.ndarray, head: np.ndarray, g: CameraGeometry) -> np.ndarray:
    """The paper's equations transcribed literally, one box at a time."""
    out = []
    K_inv = np.linalg.inv(g.K)
    for f, h in zip(foot, head, strict=True):
        uf = cv2.undistortPoints(f.reshape(1, 1, 2), g.K, g.distortion, P=g.K, criteria=CRITERIA)
        uh = cv2.undistortPoints(h.reshape(1, 1, 2), g.K, g.distortion, P=g.K, criteria=CRITERIA)
        uf, uh = uf.reshape(2), uh.reshape(2)
        _, y_fwd, w = g.homography @ np.array([uf[0], uf[1], 1.0])
        z = y_fwd / w + g.camera_position[1]
        p_foot = z * K_inv @ np.array([uf[0], uf[1], 1.0])
        p_head = z * K_inv @ np.array([uh[0], uh[1], 1.0])
        out.append(p_foot[1] - p_head[1])
    return np.array(out)


@pytest.mark.parametrize("seed", range(12))
def test_vertical_recovers_exact_heights_for_random_cameras(seed: int) -> None:
    scene = random_scene(np.random.default_rng(seed))
    est = estimate_heights_from_points(
        scene.foot_px, scene.head_px, scene.geometry, method="vertical", sigma_px=0
    )
    assert est.method == "vertical"
    assert all(r is None for r in est.reason)
    np.testing.assert_array_less(np.abs(est.height_m / scene.heights_m - 1), 1e-6)
    np.testing.assert_allclose(est.ground_xz_m, scene.ground_xz_m, rtol=1e-6, atol=1e-6)
    depth = scene.pose.ground_to_camera(scene.ground_xz_m)[:, 2]
    np.testing.assert_allclose(est.distance_m, depth, rtol=1e-6)


@pytest.mark.parametrize("seed", range(6))
def test_mohe_matches_the_papers_equations_box_by_box(seed: int) -> None:
    scene = random_scene(np.random.default_rng(100 + seed))
    est = estimate_heights_from_points(
        scene.foot_px, scene.head_px, scene.geometry, method="mohe", sigma_px=0
    )
    expected = paper_per_box(scene.foot_px, scene.head_px, scene.geometry)
    assert est.method == "mohe"
    np.testing.assert_allclose(est.height_m, expected, rtol=1e-9)


@pytest.mark.parametrize("seed", range(6))
def test_mohe_and_vertical_agree_for_a_level_camera(seed: int) -> None:
    scene = random_scene(np.random.default_rng(200 + seed), pitch_deg=0.0, roll_deg=0.0)
    mohe = estimate_heights_from_points(scene.foot_px, scene.head_px, scene.geometry,
                                        method="mohe", sigma_px=0)
    vertical = estimate_heights_from_points(scene.foot_px, scene.head_px, scene.geometry,
                                            method="vertical", sigma_px=0)
    np.testing.assert_allclose(mohe.height_m, vertical.height_m, rtol=1e-9)
    np.testing.assert_allclose(mohe.distance_m, vertical.distance_m, rtol=1e-9)


# Relative error (%) of mohe for a 1.75 m person straight ahead at 5, 10, 20, 40 m, camera
# 1.5 m high, f = 1000 px, no distortion; vertical is exact. Measured and documented here.
PITCH_PARTING_PERCENT = {
    5.0: [-1.38, -0.32, 0.22, 0.49],
    10.0: [-1.20, 0.90, 1.99, 2.54],
    15.0: [0.55, 3.73, 5.42, 6.29],
}


@pytest.mark.parametrize("pitch", sorted(PITCH_PARTING_PERCENT))
def test_how_far_mohe_parts_from_vertical_under_pitch(pitch: float) -> None:
    K = np.array([[1000.0, 0, 640], [0, 1000.0, 360], [0, 0, 1]])
    pose = GroundPose.from_mount(1.5, pitch, 0.0)
    g = make_geometry(K, np.zeros(0), pose)
    ground = np.column_stack([np.zeros(4), [5.0, 10.0, 20.0, 40.0]])
    foot3 = pose.ground_to_camera(ground)
    head3 = foot3 + 1.75 * pose.up
    foot, head = (p @ K.T for p in (foot3, head3))
    foot, head = foot[:, :2] / foot[:, 2:], head[:, :2] / head[:, 2:]
    mohe = estimate_heights_from_points(foot, head, g, method="mohe", sigma_px=0).height_m
    vertical = estimate_heights_from_points(foot, head, g, method="vertical", sigma_px=0).height_m
    np.testing.assert_allclose(vertical, 1.75, rtol=1e-9)
    np.testing.assert_allclose((mohe / 1.75 - 1) * 100, PITCH_PARTING_PERCENT[pitch], atol=0.01)


def test_paper_scene_00_profile_reproduces_hand_checked_boxes() -> None:
    profile = load_profile(CALIBRATIONS / "mohe-paper-00.json")
    boxes = np.array([[600.0, 250.0, 680.0, 600.0], [900.0, 330.0, 940.0, 450.0],
                      [300.0, 200.0, 360.0, 500.0]])
    est = estimate_heights(boxes, profile.geometry(), sigma_px=0)
    assert est.method == "mohe"  # a free homography: the paper's method by default

    # Independent transcription: explicit plumb_bob model inverted by fixed-point iteration,
    # then (x, y, w) = H (u, v, 1), z = y / w + A0[1], height = z (v_f − v_h) / f_y.
    fx, fy, cx, cy = 1184.14502, 1184.04440, 638.458469, 352.082609
    k1, k2, p1, p2, k3 = 0.315766976, -2.21015226, -0.00152525537, 0.0000342399952, 7.63710136
    H = np.array([[1.21961126e-02, 1.65809204e-04, -8.29530469e00],
                  [1.00464148e-03, -6.67761076e-02, 3.53378267e01],
                  [-4.64163373e-04, 1.30278405e-02, -3.94269947e00]])

    def undistort(u: float, v: float) -> tuple[float, float]:
        xd, yd = (u - cx) / fx, (v - cy) / fy
        x, y = xd, yd
        for _ in range(200):
            r2 = x * x + y * y
            radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
            dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            x, y = (xd - dx) / radial, (yd - dy) / radial
        return fx * x + cx, fy * y + cy

    for i, (x1, y1, x2, y2) in enumerate(boxes):
        uf, vf = undistort((x1 + x2) / 2, y2)
        _, vh = undistort((x1 + x2) / 2, y1)
        _, gy, gw = H @ [uf, vf, 1.0]
        z = gy / gw + 5.1816
        expected = z * (vf - vh) / fy
        assert est.height_m[i] == pytest.approx(expected, rel=1e-9)
        assert est.distance_m[i] == pytest.approx(z, rel=1e-9)
        np.testing.assert_allclose(est.foot_px[i], [uf, vf], atol=1e-7)
    # The numbers themselves, for a reader checking by hand (first box: ~1.2 m at 4.1 m).
    np.testing.assert_allclose(est.height_m, [1.1952, 0.9437, 1.5459], atol=1e-4)


def test_sigma_matches_the_analytic_derivative_for_a_level_pinhole() -> None:
    f, h, cy = 800.0, 1.5, 360.0
    K = np.array([[f, 0, 640], [0, f, cy], [0, 0, 1]])
    g = make_geometry(K, np.zeros(0), GroundPose.from_mount(h, 0.0, 0.0))
    vf, vh = 500.0, 300.0
    est = estimate_heights(np.array([[600.0, vh, 680.0, vf]]), g, method="mohe", sigma_px=2.0)
    # height = h (v_f − v_h) / (v_f − c_y); u does not enter for a level camera.
    d_foot = h / (vf - cy) - h * (vf - vh) / (vf - cy) ** 2
    d_head = -h / (vf - cy)
    assert est.height_m[0] == pytest.approx(h * (vf - vh) / (vf - cy))
    assert est.height_sigma_m[0] == pytest.approx(2.0 * np.hypot(d_foot, d_head), rel=1e-6)
    vertical = estimate_heights(np.array([[600.0, vh, 680.0, vf]]), g, sigma_px=2.0)
    assert vertical.height_sigma_m[0] == pytest.approx(est.height_sigma_m[0], rel=1e-4)


def test_sigma_grows_with_distance_and_is_zero_without_noise() -> None:
    g = load_profile(CALIBRATIONS / "kitti.json").geometry()
    boxes = np.array([[600.0, 100.0, 640.0, 300.0], [600.0, 150.0, 640.0, 220.0]])
    est = estimate_heights(boxes, g)
    assert est.height_sigma_m[1] > est.height_sigma_m[0] > 0
    assert np.all(estimate_heights(boxes, g, sigma_px=0).height_sigma_m == 0)


def _kitti() -> CameraGeometry:
    return load_profile(CALIBRATIONS / "kitti.json").geometry()


def test_reasons_for_unmeasurable_boxes() -> None:
    g = _kitti()
    boxes = np.array([
        [600.0, 150.0, 640.0, 250.0],  # fine
        [600.0, 100.0, 640.0, 170.0],  # foot above the horizon (v < cy = 172.85)
        [600.0, 300.0, 640.0, 250.0],  # head below the foot
        [np.nan, 150.0, 640.0, 250.0],  # not a box
    ])
    est = estimate_heights(boxes, g)
    assert est.reason == (None, "foot_above_horizon", "negative_height", "invalid_box")
    assert np.isfinite(est.height_m[0]) and np.all(np.isnan(est.height_m[1:]))
    assert np.isnan(est.distance_m[1]) and np.isfinite(est.distance_m[2])


def test_outside_roi_keeps_distance_but_no_height() -> None:
    g = load_profile(CALIBRATIONS / "mohe-paper-00.json").geometry()
    # Foot at v = 380 on the left is below the horizon (v ≈ 325) but above the ROI edge.
    est = estimate_heights(np.array([[80.0, 200.0, 120.0, 380.0]]), g)
    assert est.reason == ("outside_roi",)
    assert not est.in_roi[0] and np.isnan(est.height_m[0]) and est.distance_m[0] > 0


def test_behind_camera_for_a_homography_with_an_offset_origin() -> None:
    K = np.array([[700.0, 0, 640], [0, 700.0, 360], [0, 0, 1]])
    pose = GroundPose.from_mount(1.5, 0.0, 0.0)
    # A free homography whose A0 puts ground points nearer than 20 m behind the camera.
    g = CameraGeometry((1280, 720), K, "none", np.zeros(0), pose.image_to_ground(K),
                       np.array([0.0, -20.0]), None)
    est = estimate_heights(np.array([[600.0, 300.0, 680.0, 600.0], [600, 360.5, 680, 362]]), g)
    assert est.reason == ("behind_camera", None)


def test_head_ray_behind_camera_is_reported() -> None:
    g = _kitti()
    f, cx, cy = 721.5377, 609.5593, 172.8540
    foot = np.array([[cx + 2 * f, cy + 0.1 * f]])
    head = np.array([[cx - 3 * f, cy - 0.1 * f]])
    est = estimate_heights_from_points(foot, head, g)
    assert est.reason == ("head_behind_camera",)


def test_vertical_refused_for_a_free_homography() -> None:
    g = load_profile(CALIBRATIONS / "mohe-paper-01.json").geometry()
    with pytest.raises(ValueError, match="vertical"):
        estimate_heights(np.zeros((1, 4)), g, method="vertical")


@pytest.mark.parametrize("name", ["mohe-paper-00", "mohe-paper-01", "kitti"])
@pytest.mark.parametrize("method", ["auto", "mohe"])
def test_empty_input_gives_empty_arrays(name: str, method: str) -> None:
    g = load_profile(CALIBRATIONS / f"{name}.json").geometry()
    for sigma in (None, 0.0):
        est = estimate_heights(np.zeros((0, 4)), g, method=method, sigma_px=sigma)  # type: ignore[arg-type]
        assert len(est) == 0 and est.reason == ()
        assert est.foot_px.shape == (0, 2) and est.ground_xz_m.shape == (0, 2)
        assert est.height_m.shape == est.in_roi.shape == est.height_sigma_m.shape == (0,)
    assert len(estimate_heights([], g)) == 0


def test_box_shape_is_checked() -> None:
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        estimate_heights(np.zeros((3, 3)), load_profile(CALIBRATIONS / "kitti.json").geometry())


coordinate = st.floats(min_value=-2000, max_value=4000, allow_nan=False)
maybe_bad = st.one_of(coordinate, st.sampled_from([np.nan, np.inf, -np.inf]))


@settings(max_examples=60, deadline=None)
@given(
    boxes=st.lists(st.tuples(maybe_bad, coordinate, coordinate, coordinate), max_size=30),
    name=st.sampled_from(["mohe-paper-00", "mohe-paper-01", "kitti"]),
    method=st.sampled_from(["auto", "mohe"]),
)
def test_heights_are_finite_and_non_negative_or_null_with_a_reason(
    boxes: list[tuple[float, float, float, float]], name: str, method: str
) -> None:
    g = load_profile(CALIBRATIONS / f"{name}.json").geometry()
    arr = np.array(boxes, dtype=np.float64).reshape(-1, 4)
    est = estimate_heights(arr, g, method=method)  # type: ignore[arg-type]
    valid = np.array([r is None for r in est.reason], dtype=bool)
    assert np.all(np.isfinite(est.height_m[valid])) and np.all(est.height_m[valid] >= 0)
    assert np.all(np.isfinite(est.height_sigma_m[valid]))
    assert np.all(np.isnan(est.height_m[~valid]))
    assert set(est.reason) <= {None, *REASONS}
    bad = ~np.all(np.isfinite(arr), axis=1)
    assert all(est.reason[i] == "invalid_box" for i in np.flatnonzero(bad))

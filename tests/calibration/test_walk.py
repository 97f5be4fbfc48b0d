"""The walk fit: a camera from head/foot pairs, on exact synthetic walks with noise and outliers."""

from __future__ import annotations

import numpy as np
import pytest

from app.calibration.errors import CalibrationError
from app.calibration.lens import centred_k
from app.calibration.walk import HeightPrior, fit_walk, predict_head_px
from app.geometry.henet import estimate_heights_from_points
from app.geometry.pose import GroundPose
from app.geometry.uncertainty import calibration_height_sigma, mount_geometry
from bench.walk_scenes import Camera, scene_edges, visible_walk, zigzag_walk

SIZE = (1920, 1080)


def camera(h: float = 4.0, pitch: float = 18.0, roll: float = 2.0, f: float = 1100.0) -> Camera:
    return Camera(SIZE, centred_k(f, SIZE), GroundPose.from_mount(h, pitch, roll), h, pitch, roll)


def test_predicted_head_is_where_the_vertical_method_measures_the_height() -> None:
    cam = camera()
    foot = np.array([[900.0, 800.0], [200.0, 1000.0], [1500.0, 600.0]])
    head = predict_head_px(foot, np.array([1.7, 1.2, 2.0]), cam.K, cam.pose)
    est = estimate_heights_from_points(foot, head, mount_geometry(SIZE, cam.K, cam.pose),
                                       method="vertical", sigma_px=0.0)
    np.testing.assert_allclose(est.height_m, [1.7, 1.2, 2.0], atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_known_walker_with_outliers_recovers_the_camera(seed: int) -> None:
    rng = np.random.default_rng(seed)
    cam = camera()
    walk = visible_walk(rng, cam, 25, 1.78, noise_px=1.5, outlier_share=0.2)
    fit = fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.78, focal_px=cam.focal_px,
                   sigma_px=1.5)
    assert fit.height_m == pytest.approx(cam.height_m, rel=0.02)
    assert abs(fit.pitch_deg - cam.pitch_deg) < 0.5
    assert abs(fit.roll_deg - cam.roll_deg) < 0.5
    # The outliers the scene planted are the ones marked (a cut box of a few px may pass).
    assert (~fit.inlier & walk.outlier).sum() >= walk.outlier.sum() - 1
    assert not (~fit.inlier & ~walk.outlier).any()
    # The reported σ is honest: the errors are within 4σ.
    assert abs(fit.height_m - cam.height_m) < 4 * fit.sigma["height_m"]
    assert abs(fit.pitch_deg - cam.pitch_deg) < 4 * fit.sigma["pitch_deg"]
    assert fit.rms_px < 4.0


def test_focal_length_is_fitted_when_not_given() -> None:
    rng = np.random.default_rng(5)
    cam = camera(h=6.0, pitch=25.0, f=1500.0)
    walk = visible_walk(rng, cam, 30, 1.70, noise_px=1.0)
    fit = fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.70, sigma_px=1.0)
    # The focal length and the lens's k1 are fitted with the mount, one joint covariance.
    assert fit.focal_fitted
    assert fit.parameters == ("height_m", "pitch_deg", "roll_deg", "focal_px", "k1")
    assert fit.focal_px == pytest.approx(1500.0, rel=0.03)
    assert fit.height_m == pytest.approx(6.0, rel=0.02)
    assert fit.covariance.shape == (5, 5)


def test_person_prior_with_tracks_gives_the_scale_within_the_prior() -> None:
    rng = np.random.default_rng(9)
    cam = camera(h=3.0, pitch=12.0, roll=0.0)
    heights = np.repeat([1.66, 1.74, 1.71, 1.69], 10)
    walk = visible_walk(rng, cam, 40, heights, noise_px=1.0)
    track = np.repeat(["a", "b", "c", "d"], 10)
    fit = fit_walk(walk.head_px, walk.foot_px, SIZE, track=track, focal_px=cam.focal_px,
                   prior=HeightPrior(1.70, 0.07))
    assert fit.height_m == pytest.approx(3.0, rel=0.04)
    assert abs(fit.pitch_deg - 12.0) < 0.5
    # Each track's height is its own, shared by its rows.
    assert len(np.unique(np.round(fit.object_height_m, 9))) == 4


def test_calibration_sigma_grows_with_distance() -> None:
    cam = camera()
    foot = np.array([[960.0, 1000.0], [960.0, 500.0]])
    head = predict_head_px(foot, np.array([1.7, 1.7]), cam.K, cam.pose)
    cov = np.diag([0.02, 0.2, 0.1]) ** 2
    sigma = calibration_height_sigma(foot, head, cam.K, (4.0, 18.0, 2.0), cov)
    assert 0 < sigma[0] < sigma[1]
    # A height error from the camera height alone is exactly proportional to it.
    only_h = calibration_height_sigma(foot, head, cam.K, (4.0, 18.0, 2.0),
                                      np.diag([0.04**2, 0.0, 0.0]))
    np.testing.assert_allclose(only_h, 1.7 * 0.04 / 4.0, rtol=1e-6)


def test_too_few_observations_are_refused() -> None:
    walk = visible_walk(np.random.default_rng(0), camera(), 4, 1.7)
    with pytest.raises(CalibrationError, match=r"only 4 usable .* need at least 5"):
        fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.7)


def test_feet_in_a_few_rows_are_refused() -> None:
    cam = camera()
    foot = np.column_stack([np.linspace(100, 1800, 12), np.full(12, 700.0)])
    foot[:, 1] += np.tile([0.0, 20.0], 6)
    head = predict_head_px(foot, np.full(12, 1.7), cam.K, cam.pose)
    with pytest.raises(CalibrationError, match="Walk towards and away"):
        fit_walk(head, foot, SIZE, height_m=1.7, focal_px=cam.focal_px)


def test_feet_along_one_line_are_refused_for_roll() -> None:
    cam = camera()
    foot = np.column_stack([np.full(12, 960.0), np.linspace(450, 1050, 12)])
    head = predict_head_px(foot, np.full(12, 1.7), cam.K, cam.pose)
    with pytest.raises(CalibrationError, match="roll"):
        fit_walk(head, foot, SIZE, height_m=1.7, focal_px=cam.focal_px)


def test_a_fit_on_its_bounds_is_refused() -> None:
    # Heights of 3 cm claimed for people 1.8 m tall: the camera would be 7 cm up.
    rng = np.random.default_rng(1)
    walk = visible_walk(rng, camera(), 20, 1.8, noise_px=1.0)
    with pytest.raises(CalibrationError, match="bound of its camera height"):
        fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=0.03, focal_px=1100.0)


def others_error(fit_cam: Camera | object, cam: Camera, rng: np.random.Generator,
                 heights: tuple[float, ...] = (1.55, 1.68, 1.80, 1.92)) -> float:
    """Largest relative error of other people's mean heights measured with a fit."""
    from app.calibration.walk import WalkFit

    assert isinstance(fit_cam, WalkFit)
    worst = 0.0
    for true_h in heights:
        walk = visible_walk(rng, cam, 15, true_h, noise_px=1.0)
        foot = fit_undistort(fit_cam, walk.foot_px)
        head = fit_undistort(fit_cam, walk.head_px)
        est = estimate_heights_from_points(foot, head,
                                           mount_geometry(SIZE, fit_cam.K, fit_cam.pose),
                                           method="vertical", sigma_px=0.0)
        worst = max(worst, abs(float(np.mean(est.height_m)) / true_h - 1.0))
    return worst


def fit_undistort(fit: object, px: np.ndarray) -> np.ndarray:
    from app.calibration.walk import WalkFit, radial_undistort

    assert isinstance(fit, WalkFit)
    if fit.k1 is None or fit.k1 == 0:
        return px
    radius = 0.5 * float(np.hypot(*SIZE))
    kappa = fit.k1 * (radius / fit.focal_px) ** 2
    return radial_undistort(px, (fit.cx, fit.cy), radius, kappa)


@pytest.mark.parametrize(("pitch", "f"), [(0.0, 1100.0), (3.0, 9000.0), (18.0, 2600.0)])
def test_nearly_level_camera_is_calibrated_with_the_lens_prior(pitch: float, f: float) -> None:
    # Level or telephoto cameras: every focal length explains the parallel head-foot lines,
    # but the heights of other people barely depend on it; the lens prior sets f and its σ.
    rng = np.random.default_rng(3)
    cam = camera(h=3.0, pitch=pitch, roll=0.5, f=f)
    walk = visible_walk(rng, cam, 30, 1.70, noise_px=1.0, max_distance_m=150.0)
    fit = fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.70, sigma_px=1.0)
    assert fit.focal_fitted and np.isfinite(fit.sigma["focal_px"])
    assert others_error(fit, cam, rng) < 0.01
    from app.calibration.verdict import judge_walk, verdict_sentence
    from app.calibration.walk import fitted_hfov_deg

    judged = judge_walk(fit, SIZE)
    # a 12° telephoto is doubted
    assert judged.grade != "doubtful" or fitted_hfov_deg(fit, SIZE) < 15
    if pitch < 2:
        assert fit.focal_from_prior and "lens prior" in verdict_sentence(judged)


def test_a_short_walk_with_one_rough_mark_is_not_refused() -> None:
    # Five rows, one marked 6 px off: too few to tell an outlier from the noise.
    rng = np.random.default_rng(4)
    cam = camera(h=3.5, pitch=20.0, roll=0.0)
    walk = visible_walk(rng, cam, 5, 1.75, noise_px=0.3)
    walk.head_px[2, 1] -= 6.0
    fit = fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.75, focal_px=cam.focal_px)
    assert fit.inlier.all()
    assert fit.height_m == pytest.approx(3.5, rel=0.05)


def test_chessboard_intrinsics_with_unequal_focal_lengths_are_used_as_given() -> None:
    # The paper's camera: fx != fy, principal point off-centre, plumb-bob distortion.
    from app.geometry.camera import distort_points

    K = np.array([[1184.145, 0.0, 951.2], [0.0, 1184.044, 555.7], [0.0, 0.0, 1.0]])
    coefficients = np.array([-0.21, 0.05, 0.0005, -0.0003, 0.0])
    pose = GroundPose.from_mount(4.2, 22.0, 1.0)
    cam = Camera(SIZE, K, pose, 4.2, 22.0, 1.0)
    rng = np.random.default_rng(8)
    walk = visible_walk(rng, cam, 30, 1.78, noise_px=0.0)
    head = distort_points(walk.head_px, K, "plumb_bob", coefficients) + rng.normal(0, 1, (30, 2))
    foot = distort_points(walk.foot_px, K, "plumb_bob", coefficients) + rng.normal(0, 1, (30, 2))
    fit = fit_walk(head, foot, SIZE, height_m=1.78, K=K,
                   distortion=("plumb_bob", coefficients.tolist()))
    assert not fit.focal_fitted and fit.k1 is None
    np.testing.assert_allclose(fit.K, K)
    assert fit.height_m == pytest.approx(4.2, rel=0.02)
    assert abs(fit.pitch_deg - 22.0) < 0.5


@pytest.mark.parametrize("kappa", [-0.12, -0.06])
def test_barrel_distortion_is_fitted_with_the_pose(kappa: float) -> None:
    rng = np.random.default_rng(21)
    cam = Camera(SIZE, centred_k(1000.0, SIZE), GroundPose.from_mount(5.0, 24.0, 1.0), 5.0,
                 24.0, 1.0, kappa=kappa)
    walk = visible_walk(rng, cam, 60, 1.74, noise_px=1.0)
    fit = fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.74, focal_px=1000.0,
                   fit_k1=True)
    assert fit.k1 is not None and fit.k1_sigma is not None
    assert abs(fit.k1 - cam.k1) < max(3 * fit.k1_sigma, 0.03)
    plain = fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.74, focal_px=1000.0,
                     fit_k1=False)
    assert others_error(fit, cam, np.random.default_rng(2)) < 0.01
    assert others_error(fit, cam, np.random.default_rng(2)) < others_error(
        plain, cam, np.random.default_rng(2))


def test_every_track_shapes_the_geometry_and_the_walker_sets_the_scale() -> None:
    rng = np.random.default_rng(12)
    cam = camera(h=4.0, pitch=15.0, roll=1.0)
    walker = visible_walk(rng, cam, 8, 1.78, noise_px=1.0)
    crowd_heights = np.repeat([1.55, 1.62, 1.85, 1.93], 12)
    crowd = visible_walk(rng, cam, 48, crowd_heights, noise_px=1.0)
    head = np.concatenate([walker.head_px, crowd.head_px])
    foot = np.concatenate([walker.foot_px, crowd.foot_px])
    heights = np.concatenate([np.full(8, 1.78), np.full(48, np.nan)])
    track = ["walker"] * 8 + [f"p{i // 12}" for i in range(48)]
    fit = fit_walk(head, foot, SIZE, height_m=heights, track=track, focal_px=cam.focal_px)
    assert fit.height_m == pytest.approx(4.0, rel=0.02)
    # Each unknown person keeps their own height, not the prior's 1.70 m.
    per_track = [float(np.mean(fit.object_height_m[8 + 12 * i: 20 + 12 * i])) for i in range(4)]
    np.testing.assert_allclose(per_track, [1.55, 1.62, 1.85, 1.93], rtol=0.015)


def test_noise_and_posture_scatter_are_fitted() -> None:
    rng = np.random.default_rng(30)
    cam = camera(h=3.0, pitch=18.0, roll=0.0, f=1400.0)
    walk = visible_walk(rng, cam, 200, 1.70, noise_px=1.0, posture_m=0.03)
    fit = fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.70, focal_px=1400.0,
                   sigma_px=3.0)
    assert fit.sigma_px == pytest.approx(1.0, rel=0.25)
    assert fit.posture_sigma_m == pytest.approx(0.03, rel=0.3)
    assert fit.noise_scale == pytest.approx(1.0, rel=0.3)
    cov = fit.coverage
    assert cov["depth_m"][0] < cov["depth_m"][1]
    assert 0 <= cov["foot_v_px"][0] < cov["foot_v_px"][1] <= SIZE[1]


def test_marks_outside_the_image_size_are_refused() -> None:
    rng = np.random.default_rng(0)
    walk = visible_walk(rng, camera(), 20, 1.7)
    with pytest.raises(CalibrationError, match=r"outside the 1280x720 image.*--image-size"):
        fit_walk(walk.head_px, walk.foot_px, (1280, 720), height_m=1.7)
    # Marks of a 720x480 camera given 1920x1080: all crowded into the top-left corner.
    small = Camera((720, 480), centred_k(600.0, (720, 480)), GroundPose.from_mount(3, 15, 0),
                   3.0, 15.0, 0.0)
    walk = visible_walk(rng, small, 20, 1.7)
    with pytest.raises(CalibrationError, match=r"smaller image.*--image-size"):
        fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.7)


@pytest.mark.parametrize("seed", range(6))
def test_the_walk_the_guide_asks_for_calibrates_the_camera_within_one_percent(seed: int) -> None:
    # docs/calibration.md: walk from near to far, zig-zagging across the view, filmed (40
    # frames kept), the lens from its datasheet and a frame of the scene; a barrel lens,
    # gait and a fifth of the boxes wrong.
    from bench.bench_walk import draw_camera

    rng = np.random.default_rng(seed)
    cam = draw_camera(rng)
    walk = zigzag_walk(rng, cam, 1.75, noise_px=1.5, posture_m=0.017, outlier_share=0.2)
    fit = fit_walk(walk.head_px, walk.foot_px, cam.image_size, height_m=1.75, sigma_px=1.5,
                   focal_px=cam.focal_px, fit_k1=True, lines=scene_edges(rng, cam))
    assert len(walk.foot_px) >= 35
    assert abs(fit.height_m / cam.height_m - 1.0) <= 0.01
    assert abs(fit.pitch_deg - cam.pitch_deg) <= 0.5

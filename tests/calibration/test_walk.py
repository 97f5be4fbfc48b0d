"""The walk fit: a camera from head/foot pairs, on exact synthetic walks with noise and outliers."""

from __future__ import annotations

import numpy as np
import pytest

from app.calibration.chessboard import CalibrationError
from app.calibration.lens import centred_k
from app.calibration.walk import HeightPrior, fit_walk, predict_head_px
from app.geometry.henet import estimate_heights_from_points
from app.geometry.pose import GroundPose
from app.geometry.uncertainty import calibration_height_sigma, mount_geometry
from bench.walk_scenes import Camera, visible_walk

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
    assert fit.focal_fitted and fit.parameters[-1] == "focal_px"
    assert fit.focal_px == pytest.approx(1500.0, rel=0.03)
    assert fit.height_m == pytest.approx(6.0, rel=0.02)
    assert fit.covariance.shape == (4, 4)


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
    sigma = calibration_height_sigma(foot, head, SIZE, cam.K, (4.0, 18.0, 2.0), cov)
    assert 0 < sigma[0] < sigma[1]
    # A height error from the camera height alone is exactly proportional to it.
    only_h = calibration_height_sigma(foot, head, SIZE, cam.K, (4.0, 18.0, 2.0),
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


def test_level_camera_without_intrinsics_asks_for_a_field_of_view() -> None:
    rng = np.random.default_rng(3)
    cam = camera(h=3.0, pitch=0.0, roll=0.0)
    walk = visible_walk(rng, cam, 30, 1.7, noise_px=1.0)
    with pytest.raises(CalibrationError, match="--hfov-deg"):
        fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.7)
    fit = fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.7, focal_px=cam.focal_px)
    assert fit.height_m == pytest.approx(3.0, rel=0.02)


def test_a_fit_on_its_bounds_is_refused() -> None:
    # Heights of 3 cm claimed for people 1.8 m tall: the camera would be 7 cm up.
    rng = np.random.default_rng(1)
    walk = visible_walk(rng, camera(), 20, 1.8, noise_px=1.0)
    with pytest.raises(CalibrationError, match="bound of its camera height"):
        fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=0.03, focal_px=1100.0)


def test_a_fitted_lens_no_fixed_camera_carries_is_called_doubtful() -> None:
    # A 1920-wide frame through a 450 px lens without distortion (a 130° field of view): the
    # fit recovers it, but a fitted lens that wide (or one narrower than 15°) is more often
    # the fit trading focal length for distance than a real lens, so the verdict says so.
    from app.calibration.walk import verdict

    rng = np.random.default_rng(11)
    wide = camera(h=4.0, pitch=30.0, roll=0.5, f=450.0)
    walk = visible_walk(rng, wide, 30, 1.70, noise_px=1.0)
    fit = fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.70, sigma_px=1.0)
    assert fit.focal_px == pytest.approx(450.0, rel=0.05)
    word, sentence = verdict(fit, SIZE, walk.foot_px)
    assert word == "doubtful" and "--hfov-deg" in sentence and "130° lens" in sentence
    # The same lens given: the fit is the user's, nothing to doubt.
    given = fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.70, sigma_px=1.0,
                     focal_px=450.0)
    assert verdict(given, SIZE, walk.foot_px)[0] != "doubtful"
    # An ordinary 1500 px lens fitted: not doubtful.
    usual = camera(h=6.0, pitch=25.0, f=1500.0)
    walk = visible_walk(np.random.default_rng(5), usual, 30, 1.70, noise_px=1.0)
    fit = fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.70, sigma_px=1.0)
    assert verdict(fit, SIZE, walk.foot_px)[0] != "doubtful"


def test_an_undetermined_focal_length_is_refused_not_reported_exact() -> None:
    # A 9000 px lens on a nearly level camera (pitch 3°): the focal length trades with the
    # distance. Its variance once came out of pinv as ~0 (a 1e-7 px σ: pinv's cut-off,
    # relative to the largest eigenvalue, dropped the focal direction because the
    # parameters' units differ by orders); scaled columns give it its real size, and the
    # fit is refused asking for the lens, as for a level camera.
    rng = np.random.default_rng(11)
    tele = camera(h=3.0, pitch=3.0, roll=0.5, f=9000.0)  # people 27-93 m away
    walk = visible_walk(rng, tele, 30, 1.70, noise_px=1.0, max_distance_m=150.0)
    with pytest.raises(CalibrationError, match="focal length is not determined"):
        fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.70, sigma_px=1.0)
    fit = fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.70, sigma_px=1.0,
                   focal_px=9000.0)
    assert fit.height_m == pytest.approx(3.0, rel=0.05)

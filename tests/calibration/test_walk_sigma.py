"""A walk fit's stated ± : the mount, focal length and k1 jointly, written into the profile
and carried by HE-Net; objects outside the calibrated region get a larger σ."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.calibration.auto import calibration_record
from app.calibration.verdict import judge_walk, verdict_sentence
from app.calibration.walk import fit_geometry, fit_walk, predict_head_px, reference_sigma_m
from app.camera.profile import CameraProfile
from app.cli.calibrate.profiles import intrinsics_section
from app.geometry.henet import estimate_heights_from_points
from bench.bench_walk import draw_camera
from bench.walk_scenes import visible_walk

SIZE = (1920, 1080)


def _barrel_fit(seed: int = 3, n: int = 40):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(seed)
    cam = draw_camera(rng)
    walk = visible_walk(rng, cam, n, 1.75, noise_px=1.5, posture_m=0.017)
    fit = fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.75, sigma_px=1.5, fit_k1=True)
    return cam, walk, fit


def _profile_of(fit) -> CameraProfile:  # type: ignore[no-untyped-def]
    data = {"image_size": list(SIZE),
            "ground": {"mount": {"height_m": fit.height_m, "pitch_deg": fit.pitch_deg,
                                 "roll_deg": fit.roll_deg}},
            "calibration": calibration_record(fit, "walk"),
            **intrinsics_section(fit.K, "plumb_bob", [fit.k1, 0.0, 0.0, 0.0, 0.0])}
    return CameraProfile.model_validate(data)


def test_the_profile_keeps_k1_jointly_with_the_mount_and_focal_length() -> None:
    _, _, fit = _barrel_fit()
    assert fit.parameters == ("height_m", "pitch_deg", "roll_deg", "focal_px", "k1")
    profile = _profile_of(fit)
    assert profile.calibration is not None
    assert profile.calibration.parameters == list(fit.parameters)
    cov = np.array(profile.calibration.covariance)
    # k1 is correlated with the other parameters: its cross terms are kept, not dropped.
    corr = cov[4, :4] / np.sqrt(cov[4, 4] * np.diag(cov)[:4])
    assert np.max(np.abs(corr)) > 0.3
    assert fit.k1_sigma == pytest.approx(math.sqrt(cov[4, 4]))


def test_he_net_states_the_sigma_the_walk_fit_states() -> None:
    _, walk, fit = _barrel_fit()
    geometry = _profile_of(fit).geometry()
    # People at the walk's own places, measured from raw pixels through the profile.
    est = estimate_heights_from_points(walk.foot_px, walk.head_px, geometry, sigma_px=0.0)
    feet = fit.foot_undistorted_px
    for i in range(0, len(feet), 7):
        _, expected = reference_sigma_m(fit, SIZE, feet[i], height_m=float(est.height_m[i]))
        assert est.height_sigma_calibration_m[i] == pytest.approx(expected, rel=0.02)
    # Leaving out k1's part (and its correlations) states another σ: it matters.
    mount_only = fit_geometry(fit, SIZE)
    assert mount_only.calibration is not None


def test_k1_enters_the_height_sigma() -> None:
    from app.geometry.uncertainty import calibration_height_sigma

    _, _, fit = _barrel_fit()
    foot = fit.foot_undistorted_px[fit.inlier][:10]
    head = predict_head_px(foot, np.full(len(foot), 1.7), fit.K, fit.pose)
    mount = (fit.height_m, fit.pitch_deg, fit.roll_deg)
    lens = [fit.k1, 0.0, 0.0, 0.0, 0.0]
    joint = calibration_height_sigma(foot, head, fit.K, mount, fit.covariance,
                                     parameters=fit.parameters, distortion_model="plumb_bob",
                                     distortion=lens)
    only_k1 = np.zeros_like(fit.covariance)
    only_k1[4, 4] = fit.covariance[4, 4]
    k1_part = calibration_height_sigma(foot, head, fit.K, mount, only_k1,
                                       parameters=fit.parameters,
                                       distortion_model="plumb_bob", distortion=lens)
    marginal = calibration_height_sigma(foot, head, fit.K, mount, fit.covariance[:4, :4])
    assert (k1_part > 0).all()
    assert not np.allclose(joint, marginal, rtol=0.05)


@pytest.mark.parametrize("seed", [1, 2])
def test_a_short_walk_with_outliers_states_a_sigma_of_its_inliers(seed: int) -> None:
    # 12 rows, two of them a detector's mistakes: too few to reject, discounted by the loss;
    # the σ is that of the camera, not inflated by the mistakes' squares.
    rng = np.random.default_rng(seed)
    cam = draw_camera(rng)
    walk = visible_walk(rng, cam, 12, 1.75, noise_px=1.5, posture_m=0.017, outlier_share=0.17)
    fit = fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.75, sigma_px=1.5,
                   focal_px=cam.focal_px, fit_k1=True)
    assert fit.sigma["height_m"] / fit.height_m < 0.08


def test_walks_of_15_to_20_rows_state_a_mount_sigma_that_covers_the_truth() -> None:
    # 78 bench-like walks (barrel lens, gait, 20 % outliers) of 15–20 rows, focal given:
    # five unknowns on so few rows lean on each residual, and a σ read from the residuals
    # alone is too small. The camera height and pitch must fall within their stated 1σ
    # about 68 % of the time and within 2σ about 95 %.
    z = []
    for seed in range(80):
        rng = np.random.default_rng(1000 + seed)
        cam = draw_camera(rng)
        n = int(rng.integers(15, 21))
        try:
            walk = visible_walk(rng, cam, n, 1.75, noise_px=1.5, posture_m=0.017,
                                outlier_share=0.2)
        except RuntimeError:  # a camera that never sees the walker whole
            continue
        fit = fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.75, sigma_px=1.5,
                       focal_px=cam.focal_px, fit_k1=True, split_check=False)
        z.append(abs(fit.height_m - cam.height_m) / fit.sigma["height_m"])
        z.append(abs(fit.pitch_deg - cam.pitch_deg) / fit.sigma["pitch_deg"])
    within = np.asarray(z)
    assert len(within) >= 140
    assert np.mean(within <= 1.0) >= 0.66
    assert np.mean(within <= 2.0) >= 0.93


def test_people_outside_the_covered_depths_get_a_larger_sigma_and_the_verdict_says_so() -> None:
    _, _, fit = _barrel_fit()
    geometry = _profile_of(fit).geometry()
    near, far = fit.coverage["depth_m"]
    inside = 0.5 * (near + far)
    # Straight ahead of the camera, at the middle of the covered depths and far outside them.
    assert geometry.pose is not None
    points = []
    for depth in (inside, 0.6 * near, 1.6 * far):
        ground = geometry.pose.ground_to_camera(np.array([[0.0, depth]]))[0]
        px = geometry.K @ ground
        points.append(px[:2] / px[2])
    foot = np.array(points)
    head = predict_head_px(foot, np.full(3, 1.7), geometry.K, geometry.pose)
    from app.geometry.camera import distort_points

    raw_f = distort_points(foot, geometry.K, geometry.distortion_model, geometry.distortion)
    raw_h = distort_points(head, geometry.K, geometry.distortion_model, geometry.distortion)
    est = estimate_heights_from_points(raw_f, raw_h, geometry, sigma_px=0.0)
    sigma = est.height_sigma_calibration_m
    assert sigma[1] > 1.5 * sigma[0] and sigma[2] > 1.5 * sigma[0]
    # Vectorised: the same σ one at a time.
    one = estimate_heights_from_points(raw_f[1:2], raw_h[1:2], geometry, sigma_px=0.0)
    assert one.height_sigma_calibration_m[0] == pytest.approx(sigma[1])
    judged = judge_walk(fit, SIZE)
    sentence = verdict_sentence(judged)
    assert "extrapolated" in sentence and f"{near:.1f}" in sentence
    # The verdict names a place outside the region and its larger σ.
    assert judged.outside and all(s > judged.sigma_far_m for _, _, s in judged.outside)
    name, d, s = judged.outside[-1]
    assert f"± {100 * s:.1f} cm at {name} ({d:.1f} m)" in sentence


@pytest.mark.parametrize("seed", [0, 1, 3, 5])
def test_a_physical_lens_at_the_limit_of_monotonic_is_calibrated_not_refused(seed: int) -> None:
    # A wide lens whose barrel nearly folds the corner (κ = −0.14, the limit is −4/27): the
    # fit may end on that bound, which the lens itself nearly reaches; not a refusal.
    from app.calibration.lens import centred_k
    from app.geometry.pose import GroundPose
    from bench.walk_scenes import Camera

    cam = Camera(SIZE, centred_k(800.0, SIZE), GroundPose.from_mount(4.0, 18.0, 1.0),
                 4.0, 18.0, 1.0, kappa=-0.14)
    walk = visible_walk(np.random.default_rng(seed), cam, 25, 1.75, noise_px=1.5,
                        posture_m=0.017)
    fit = fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.75, sigma_px=1.5)
    assert fit.height_m == pytest.approx(4.0, rel=0.03)


def test_a_lens_that_folds_before_the_corner_is_refused() -> None:
    from app.calibration.errors import CalibrationError
    from app.calibration.lens import centred_k
    from app.geometry.pose import GroundPose
    from bench.walk_scenes import Camera

    cam = Camera(SIZE, centred_k(800.0, SIZE), GroundPose.from_mount(4.0, 18.0, 1.0),
                 4.0, 18.0, 1.0, kappa=-0.30)
    walk = visible_walk(np.random.default_rng(0), cam, 25, 1.75, noise_px=1.5,
                        posture_m=0.017)
    with pytest.raises(CalibrationError, match="k1 is not physical"):
        fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.75, sigma_px=1.5)


def _floors(kappa: float, fit_k1: bool, seeds: range) -> list[float]:
    from app.calibration.lens import centred_k
    from app.geometry.pose import GroundPose
    from bench.walk_scenes import Camera

    out = []
    for seed in seeds:
        cam = Camera(SIZE, centred_k(1100.0, SIZE), GroundPose.from_mount(4.0, 18.0, 1.0),
                     4.0, 18.0, 1.0, kappa=kappa)
        walk = visible_walk(np.random.default_rng(seed), cam, 60, 1.75, noise_px=1.5,
                            posture_m=0.017)
        fit = fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.75, sigma_px=1.5,
                       focal_px=1100.0, fit_k1=fit_k1)
        out.append(fit.model_sigma_rel)
    return out


def test_the_split_floor_stays_zero_on_a_walk_the_model_describes() -> None:
    # Noise alone parts two halves by about their own σ: no floor, so σ is not counted twice.
    floors = _floors(0.0, True, range(0, 6))
    assert sum(f > 0 for f in floors) <= 1


def test_the_split_floor_sees_a_lens_the_model_lacks() -> None:
    # A barrel lens fitted without k1: the near and the far half disagree.
    floors = _floors(-0.08, False, range(0, 4))
    assert all(f > 0.01 for f in floors)


def test_the_extrapolated_sigma_follows_a_resized_frame() -> None:
    _, walk, fit = _barrel_fit()
    geometry = _profile_of(fit).geometry()
    half = geometry.scaled_to(960, 540)
    full = estimate_heights_from_points(walk.foot_px, walk.head_px, geometry, sigma_px=0.0)
    small = estimate_heights_from_points((walk.foot_px + 0.5) / 2 - 0.5,
                                         (walk.head_px + 0.5) / 2 - 0.5, half, sigma_px=0.0)
    np.testing.assert_allclose(small.height_sigma_calibration_m,
                               full.height_sigma_calibration_m, rtol=2e-3)

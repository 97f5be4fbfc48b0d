"""The verdict on a walk fit: a grade with its numbers, and the one sentence that words it."""

from __future__ import annotations

import numpy as np
import pytest

from app.calibration.lens import centred_k
from app.calibration.verdict import judge_walk, verdict_sentence
from app.calibration.walk import fit_walk
from app.cli.calibrate.report import format_walk_report
from app.geometry.pose import GroundPose
from bench.walk_scenes import Camera, visible_walk

SIZE = (1920, 1080)


def camera(h: float, pitch: float, roll: float, f: float) -> Camera:
    return Camera(SIZE, centred_k(f, SIZE), GroundPose.from_mount(h, pitch, roll), h, pitch, roll)


def test_a_fitted_lens_no_fixed_camera_carries_is_called_doubtful() -> None:
    # A 1920-wide frame through a 450 px lens without distortion (a 130° field of view): the
    # fit recovers it, but a fitted lens that wide (or one narrower than 15°) is more often
    # the fit trading focal length for distance than a real lens, so the verdict says so.
    rng = np.random.default_rng(11)
    wide = camera(h=4.0, pitch=30.0, roll=0.5, f=450.0)
    walk = visible_walk(rng, wide, 30, 1.70, noise_px=1.0)
    fit = fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.70, sigma_px=1.0)
    assert fit.focal_px == pytest.approx(450.0, rel=0.05)
    judged = judge_walk(fit, SIZE, walk.foot_px)
    assert judged.grade == "doubtful" and judged.hfov_deg == pytest.approx(130.0, abs=3.0)
    sentence = verdict_sentence(judged)
    assert sentence.startswith("doubtful:") and "--hfov-deg" in sentence
    assert "130° lens" in sentence
    # The same lens given: the fit is the user's, nothing to doubt.
    given = fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.70, sigma_px=1.0,
                     focal_px=450.0)
    assert judge_walk(given, SIZE, walk.foot_px).grade != "doubtful"
    # An ordinary 1500 px lens fitted: not doubtful.
    usual = camera(h=6.0, pitch=25.0, roll=2.0, f=1500.0)
    walk = visible_walk(np.random.default_rng(5), usual, 30, 1.70, noise_px=1.0)
    fit = fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.70, sigma_px=1.0)
    assert judge_walk(fit, SIZE, walk.foot_px).grade != "doubtful"


def test_the_grade_follows_the_far_sigma_and_the_cli_prints_the_same_sentence() -> None:
    rng = np.random.default_rng(5)
    cam = camera(h=6.0, pitch=25.0, roll=2.0, f=1500.0)
    walk = visible_walk(rng, cam, 30, 1.70, noise_px=1.0)
    fit = fit_walk(walk.head_px, walk.foot_px, SIZE, height_m=1.70, sigma_px=1.0)
    judged = judge_walk(fit, SIZE)
    rel = judged.sigma_far_m / 1.70
    expected = "well determined" if rel <= 0.01 else "usable" if rel <= 0.03 else "weak"
    assert judged.grade == expected
    assert 0 < judged.near_m <= judged.far_m and judged.sigma_near_m <= judged.sigma_far_m
    sentence = verdict_sentence(judged)
    assert f"± {100 * judged.sigma_far_m:.1f} cm at {judged.far_m:.1f} m" in sentence
    assert "covered feet in rows" in sentence  # the walk's coverage is named
    report = format_walk_report(fit, SIZE).splitlines()
    assert report[-1] == f"verdict       {sentence}"
    assert report[0].startswith(f"camera height {fit.height_m:.3f} ± ")

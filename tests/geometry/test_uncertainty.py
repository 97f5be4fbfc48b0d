"""Calibration uncertainty in height_sigma_m: stored covariance -> per-object σ parts."""

from __future__ import annotations

import numpy as np
import pytest

from app.calibration.walk import predict_head_px
from app.camera.profile import CameraProfile
from app.geometry.henet import estimate_heights_from_points

COV = np.diag([0.03, 0.3, 0.2, 15.0]) ** 2


def _profile(calibration: dict[str, object] | None) -> CameraProfile:
    data: dict[str, object] = {
        "image_size": [1920, 1080],
        "intrinsics": {"fx": 1100.0, "fy": 1100.0, "cx": 959.5, "cy": 539.5},
        "ground": {"mount": {"height_m": 4.0, "pitch_deg": 18.0, "roll_deg": 2.0}},
    }
    if calibration is not None:
        data["calibration"] = calibration
    return CameraProfile.model_validate(data)


def _walk_calibration() -> dict[str, object]:
    return {"method": "walk", "parameters": ["height_m", "pitch_deg", "roll_deg", "focal_px"],
            "covariance": COV.tolist()}


def _people(profile: CameraProfile) -> tuple[np.ndarray, np.ndarray]:
    g = profile.geometry()
    assert g.pose is not None
    foot = np.array([[960.0, 1000.0], [600.0, 700.0], [1300.0, 520.0]])
    return foot, predict_head_px(foot, np.full(3, 1.7), g.K, g.pose)


def test_a_fitted_camera_reports_both_parts_and_their_sum() -> None:
    profile = _profile(_walk_calibration())
    foot, head = _people(profile)
    est = estimate_heights_from_points(foot, head, profile.geometry(), sigma_px=1.0)
    np.testing.assert_allclose(est.height_m, 1.7, atol=1e-9)
    assert (est.height_sigma_calibration_m > 0.005).all()
    np.testing.assert_allclose(
        est.height_sigma_m, np.hypot(est.height_sigma_pixel_m, est.height_sigma_calibration_m))
    # Far people depend more on the pitch: the calibration part grows with distance.
    assert est.height_sigma_calibration_m[2] > est.height_sigma_calibration_m[0]
    plain = estimate_heights_from_points(foot, head, _profile(None).geometry(), sigma_px=1.0)
    np.testing.assert_allclose(plain.height_sigma_calibration_m, 0.0)
    np.testing.assert_allclose(plain.height_sigma_m, est.height_sigma_pixel_m)


def test_the_calibration_part_follows_a_resized_frame() -> None:
    profile = _profile(_walk_calibration())
    foot, head = _people(profile)
    full = estimate_heights_from_points(foot, head, profile.geometry(), sigma_px=0.0)
    half_geo = profile.geometry().scaled_to(960, 540)
    half = estimate_heights_from_points((foot + 0.5) / 2 - 0.5, (head + 0.5) / 2 - 0.5,
                                        half_geo, sigma_px=0.0)
    np.testing.assert_allclose(half.height_sigma_calibration_m,
                               full.height_sigma_calibration_m, rtol=1e-4)


def test_a_covariance_that_does_not_fit_is_refused() -> None:
    bad = _walk_calibration() | {"covariance": np.diag([1.0, 1.0, 1.0]).tolist()}
    with pytest.raises(ValueError, match="covariance must be 4x4"):
        _profile(bad)
    negative = _walk_calibration() | {"covariance": (-COV).tolist()}
    with pytest.raises(ValueError, match="positive semi-definite"):
        _profile(negative)

"""One rule for what a walk fit takes as given and what it fits: the CLI and the sessions."""

from __future__ import annotations

import numpy as np

from app.calibration.plan import lens_plan, profile_lens_plan
from app.camera.profile import CameraProfile

K = np.array([[1100.0, 0.0, 959.5], [0.0, 1100.0, 539.5], [0.0, 0.0, 1.0]])
MOUNT = ["height_m", "pitch_deg", "roll_deg"]


def _profile(parameters: list[str] | None, lens: list[float] | None) -> CameraProfile:
    p = len(parameters or [])
    data: dict[str, object] = {
        "image_size": [1920, 1080],
        "intrinsics": {"fx": 1100.0, "fy": 1100.0, "cx": 959.5, "cy": 539.5},
        "ground": {"mount": {"height_m": 4.0, "pitch_deg": 18.0, "roll_deg": 2.0}},
    }
    if lens is not None:
        data["distortion"] = {"model": "plumb_bob", "coefficients": lens}
    if parameters is not None:
        data["calibration"] = {"method": "walk", "parameters": parameters,
                               "covariance": (np.eye(p) * 1e-4).tolist()}
    return CameraProfile.model_validate(data)


def test_measured_intrinsics_are_used_as_given() -> None:
    plan = lens_plan(K, ("plumb_bob", [-0.2, 0.05, 0, 0, 0]), measured=True)
    assert plan.K is not None and not plan.fit_k1 and plan.distortion is not None


def test_a_profile_without_distortion_fits_k1_and_keeps_its_focal_length() -> None:
    plan = profile_lens_plan(_profile(None, None))
    assert plan.K is not None and plan.fit_k1 and plan.distortion is None


def test_a_focal_length_and_k1_an_earlier_walk_fitted_are_fitted_again() -> None:
    plan = profile_lens_plan(_profile([*MOUNT, "focal_px", "k1"], [-0.2, 0, 0, 0, 0]))
    assert plan.K is None and plan.fit_k1 and plan.distortion is None
    only_k1 = profile_lens_plan(_profile([*MOUNT, "k1"], [-0.2, 0, 0, 0, 0]))
    assert only_k1.K is not None and only_k1.fit_k1 and only_k1.distortion is None


def test_a_measured_lens_keeps_its_focal_length_unless_asked() -> None:
    lens = [-0.2, 0.05, 0.0, 0.0, 0.0]
    plan = profile_lens_plan(_profile(MOUNT, lens))
    assert plan.K is not None and not plan.fit_k1 and plan.distortion is not None
    asked = profile_lens_plan(_profile(MOUNT, lens), fit_focal=True)
    assert asked.K is None and asked.fit_k1

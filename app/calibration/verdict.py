"""How well a walk fit is determined: a grade with the numbers behind it, and its one sentence.

`judge_walk` grades a fit from the calibration σ of a 1.70 m person at the median and the
90th-percentile distance of the inlier feet: ``well determined`` (≤ 1 % far away),
``usable`` (≤ 3 %) or ``weak``; ``doubtful`` when the focal length was fitted to a field of
view outside ``LENS_HFOV_DEG``. `verdict_sentence` words a verdict once, for the calibration
session's progress (``verdict`` and ``summary``) and for ``mohe calibrate walk``/``auto``.

Why ``doubtful``: on a real surveillance clip (OpenCV's vtest.avi, whose ground is a grass
bank below a road, not one plane) a fit chose a 6° lens with people 130-190 m away at
1.8 px RMS, and the σ alone called it well determined.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from app.calibration.walk import WalkFit, fitted_hfov_deg, reference_sigma_m
from app.core.types import F64

Grade = Literal["well determined", "usable", "weak", "doubtful"]

#: Horizontal fields of view, degrees, of the lenses fixed cameras carry (telephoto
#: surveillance to fisheye-free wide angle). A fitted focal length outside them is more
#: likely a fit that traded the focal length for the distance than a real lens.
LENS_HFOV_DEG = (15.0, 120.0)

#: The reference person's height, metres, and the σ shares (of it, far away) of the grades.
REFERENCE_HEIGHT_M = 1.70
WELL_DETERMINED_REL = 0.01
USABLE_REL = 0.03


@dataclass(frozen=True)
class WalkVerdict:
    """A fit's grade and its numbers: a 1.70 m person's calibration σ (m) at ``near_m`` (the
    median inlier distance) and ``far_m`` (the 90th percentile); ``hfov_deg`` the focal
    length's field of view; ``focal_from_prior`` when the lens prior, not the walk, set a
    fitted focal length; ``coverage`` the region the inlier feet covered (`WalkFit`)."""

    grade: Grade
    near_m: float
    sigma_near_m: float
    far_m: float
    sigma_far_m: float
    hfov_deg: float
    focal_from_prior: bool
    coverage: dict[str, list[float]] = field(default_factory=dict)
    #: Where a person would be extrapolated (outside the covered region): (place, distance
    #: m, calibration σ m of a 1.70 m person there), at the frame's bottom edge and at
    #: twice the farthest covered depth straight ahead, where these lie outside it.
    outside: tuple[tuple[str, float, float], ...] = ()


def judge_walk(fit: WalkFit, image_size: tuple[int, int],
               foot_px: F64 | None = None) -> WalkVerdict:
    """The verdict on ``fit``, its distances from ``foot_px`` (N × 2 undistorted feet;
    default the fit's own)."""
    feet_all = fit.foot_undistorted_px if foot_px is None else foot_px
    inl = fit.inlier & np.isfinite(fit.distance_m)
    order = np.argsort(fit.distance_m[inl])
    feet = feet_all[inl][order]
    h = REFERENCE_HEIGHT_M
    near, sig_near = reference_sigma_m(fit, image_size, feet[len(feet) // 2], height_m=h)
    far, sig_far = reference_sigma_m(fit, image_size, feet[int(0.9 * (len(feet) - 1))],
                                     height_m=h)
    rel = sig_far / h
    grade: Grade = ("well determined" if rel <= WELL_DETERMINED_REL
                    else "usable" if rel <= USABLE_REL else "weak")
    hfov = fitted_hfov_deg(fit, image_size)
    if fit.focal_fitted and not fit.focal_from_prior and not (
            LENS_HFOV_DEG[0] <= hfov <= LENS_HFOV_DEG[1]):
        grade = "doubtful"
    return WalkVerdict(grade, near, sig_near, far, sig_far, hfov,
                       fit.focal_fitted and fit.focal_from_prior, dict(fit.coverage),
                       _outside(fit, image_size))


def _outside(fit: WalkFit, image_size: tuple[int, int]) -> tuple[tuple[str, float, float], ...]:
    """σ of a reference person at places outside the covered region (`WalkVerdict`)."""
    c = fit.coverage
    if len(c) < 3:
        return ()
    w, h = image_size
    places: list[tuple[str, F64]] = []
    bottom = np.array([0.5 * (w - 1), h - 1.0])
    if bottom[1] > c["foot_v_px"][1] + 0.02 * h:
        places.append(("the frame's bottom edge", bottom))
    far = 2.0 * c["depth_m"][1]
    ahead = fit.pose.ground_to_camera(np.array([[0.0, far]]))[0]
    px = fit.K @ ahead
    if px[2] > 0 and 0 <= px[1] / px[2] < h:
        places.append((f"{far:.0f} m ahead", px[:2] / px[2]))
    out = []
    for name, foot in places:
        try:
            d, sigma = reference_sigma_m(fit, image_size, foot, height_m=REFERENCE_HEIGHT_M)
        except (ValueError, np.linalg.LinAlgError):
            continue
        if np.isfinite(d) and d > 0 and np.isfinite(sigma):
            out.append((name, d, sigma))
    return tuple(out)


def verdict_sentence(verdict: WalkVerdict) -> str:
    """The verdict in one sentence: the grade, the reference person's σ near and far, what to
    do about a weak or doubtful fit, a focal length that comes from the lens prior (a nearly
    level camera: heights barely depend on it), and the rows, columns and depths the walk
    covered (people measured outside them are extrapolated)."""
    v = verdict
    if v.grade == "doubtful":
        advice = (f"; but the fitted focal length is a {v.hfov_deg:.0f}° lens (fixed cameras "
                  f"carry {LENS_HFOV_DEG[0]:.0f}-{LENS_HFOV_DEG[1]:.0f}°): give the lens with "
                  "--hfov-deg, --focal-mm or --intrinsics, or check that the ground is one "
                  "plane")
    elif v.grade == "well determined":
        advice = ""
    else:
        advice = "; walk more of the scene, near and far and across, for a better one"
    lens = ("; the focal length is the lens prior's (a nearly level camera: heights barely "
            "depend on it, distances do)") if v.focal_from_prior else ""
    c = v.coverage
    covered = (f"; covered feet in rows {c['foot_v_px'][0]:.0f}-{c['foot_v_px'][1]:.0f}, "
               f"columns {c['foot_u_px'][0]:.0f}-{c['foot_u_px'][1]:.0f}, at "
               f"{c['depth_m'][0]:.1f}-{c['depth_m'][1]:.1f} m (people elsewhere are "
               "extrapolated") if c else ""
    if c and v.outside:
        covered += ": " + ", ".join(f"± {100 * sigma:.1f} cm at {name} ({d:.1f} m)"
                                    for name, d, sigma in v.outside)
    covered += ")" if c else ""
    return (f"{v.grade}: a {REFERENCE_HEIGHT_M:.2f} m person reads ± {100 * v.sigma_near_m:.1f} "
            f"cm from the calibration at {v.near_m:.1f} m and ± {100 * v.sigma_far_m:.1f} cm "
            f"at {v.far_m:.1f} m{advice}{lens}{covered}")

"""The report ``mohe calibrate walk`` and ``auto`` print: a walk fit's numbers, worded."""

from __future__ import annotations

from app.calibration.verdict import judge_walk, verdict_sentence
from app.calibration.walk import WalkFit
from app.core.types import F64


def format_walk_report(fit: WalkFit, image_size: tuple[int, int],
                       foot_px: F64 | None = None) -> str:
    """Parameters ± 1σ, RMS residual, noise, inliers and the one-line verdict.

    foot_px: (N, 2) undistorted feet for the verdict's distances (default the fit's own).
    """
    s = fit.sigma
    lines = [
        f"camera height {fit.height_m:.3f} ± {s['height_m']:.3f} m",
        f"pitch         {fit.pitch_deg:.2f} ± {s['pitch_deg']:.2f}° (down)",
        f"roll          {fit.roll_deg:.2f} ± {s['roll_deg']:.2f}°",
        (f"focal length  {fit.focal_px:.1f} ± {s['focal_px']:.1f} px (fitted"
         f"{', mostly from the lens prior' if fit.focal_from_prior else ''})"
         if fit.focal_fitted else f"focal length  {fit.focal_px:.1f} px (given)"),
    ]
    if fit.k1 is not None:
        lines.append(f"lens k1       {fit.k1:+.3f} ± {fit.k1_sigma or 0.0:.3f} (fitted)")
    if fit.lines_used or fit.plumb_edges_used:
        lines.append(f"frame edges   {fit.lines_used} straight (lens k1), {fit.plumb_edges_used} "
                     "plumb (pitch and roll)")
    lines += [
        f"RMS residual  {fit.rms_px:.2f} px on the head over inliers (marking noise ≈ "
        f"{fit.sigma_px:.2f} px per coordinate, posture ≈ {100 * fit.posture_sigma_m:.1f} cm)",
        f"inliers       {int(fit.inlier.sum())}/{len(fit.inlier)}",
    ]
    if fit.model_sigma_rel > 0:
        lines.append(f"model floor   ± {100 * fit.model_sigma_rel:.1f} % of a height (the near "
                     "and far halves of the walk disagree by more than their noise)")
    lines.append(f"verdict       {verdict_sentence(judge_walk(fit, image_size, foot_px))}")
    return "\n".join(lines)

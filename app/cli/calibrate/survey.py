"""``mohe calibrate intrinsics|import|markers|mount|plane|roi``: a camera profile from a
chessboard, an imported calibration, surveyed ground markers, a typed-in mount or plane,
and an ROI."""

from __future__ import annotations

import argparse
import sys

from app.camera.store import load_profile
from app.cli.calibrate.profiles import (
    UsageError,
    existing_or_new,
    guard,
    intrinsics_from_file,
    intrinsics_from_lens,
    intrinsics_section,
    write_change,
)


@guard
def _intrinsics(args: argparse.Namespace) -> int:
    from app.calibration.chessboard import calibrate_chessboard

    try:
        cols, rows = (int(v) for v in args.pattern.lower().split("x"))
    except ValueError as exc:
        raise UsageError(f"--pattern: expected COLSxROWS, got {args.pattern!r}") from exc
    result = calibrate_chessboard(
        args.sources, pattern=(cols, rows), square_m=args.square_m, every=args.every,
        min_views=args.min_views, progress=not args.quiet,
    )
    change = intrinsics_section(result.K, "plumb_bob", result.coefficients)
    change["image_size"] = list(result.image_size)
    note = (f"RMS reprojection error {result.rms_px:.3f} px over {result.views_used} views "
            f"({result.views_seen} frames read)")
    return write_change(args, change, note)


@guard
def _import(args: argparse.Namespace) -> int:
    if args.source is not None:
        return write_change(args, intrinsics_from_file(args.source))
    existing = args.profile.exists()
    size = None
    if existing:
        size = load_profile(args.profile).image_size
    lens = intrinsics_from_lens(args, size)
    if lens is None:
        raise UsageError("give a SOURCE file, or --hfov-deg D, --focal-mm F with "
                          "--sensor-width-mm W, or --focal-px F (with --image-size WxH)")
    focal = lens["intrinsics"]["fx"]
    width = lens["image_size"][0]
    return write_change(args, lens, f"focal length {focal:.1f} px for {width} px wide")


@guard
def _markers(args: argparse.Namespace) -> int:
    import numpy as np

    from app.calibration.markers import (
        format_marker_report,
        marker_fit_problems,
        marker_pose_covariance,
        read_marker_csv,
    )
    from app.camera.profile import Distortion, Intrinsics
    from app.geometry.fitting import fit_markers

    pixels, ground = read_marker_csv(args.csv)
    data = existing_or_new(args)
    if "intrinsics" not in data:
        raise UsageError(f"{args.profile} does not exist yet and its intrinsics are not known; "
                          "give --intrinsics FILE (or --hfov-deg D --image-size WxH)")
    K = Intrinsics.model_validate(data["intrinsics"]).matrix()
    lens = Distortion.model_validate(data.get("distortion", {}))
    coefficients = np.array(lens.coefficients, dtype=np.float64)
    fit = fit_markers(pixels, ground, K, lens.model, coefficients,
                      threshold_m=args.threshold_m, threshold_px=args.threshold_px)
    print(format_marker_report(fit, np.asarray(pixels), np.asarray(ground)))
    problems = marker_fit_problems(fit, pixels, K, lens.model, coefficients,
                                   threshold_m=args.threshold_m)
    for problem in problems:
        print(f"WARNING: {problem}", file=sys.stderr)
    if problems and not args.force:
        print(f"mohe calibrate markers: {args.profile} NOT written: the fit above is poor. "
              "Check the marked rows in the table (a mis-clicked pixel, a mis-measured or "
              "mis-typed x/z, swapped axes), fix or remove them and run again; raise "
              "--threshold-m / --threshold-px if the tape measures are that rough; or add "
              "--force to write it anyway", file=sys.stderr)
        return 3
    cov = marker_pose_covariance(fit, pixels, ground, K, lens.model, coefficients)
    sigma = np.sqrt(np.diag(cov))
    print(f"pose ± 1σ: height ± {sigma[0]:.3f} m, pitch ± {sigma[1]:.2f}°, "
          f"roll ± {sigma[2]:.2f}° (stored with the profile for height_sigma_m)")
    inl = fit.pose.inliers
    change = {
        "ground": {
            "markers": [{"u": u, "v": v, "x": x, "z": z}
                        for (u, v), (x, z) in zip(pixels.tolist(), ground.tolist(),
                                                  strict=True)],
            "ransac_threshold_m": args.threshold_m, "pnp_threshold_px": args.threshold_px,
        },
        "calibration": {
            "method": "markers", "parameters": ["height_m", "pitch_deg", "roll_deg"],
            "covariance": cov.tolist(),
            "rms_px": float(np.sqrt(np.mean(fit.pose.image_residual_px[inl] ** 2))),
            "observations": len(inl), "inliers": int(inl.sum()),
        },
    }
    return write_change(args, change)


@guard
def _mount(args: argparse.Namespace) -> int:
    mount = {"height_m": args.height_m, "pitch_deg": args.pitch_deg, "roll_deg": args.roll_deg}
    return write_change(args, {"ground": {"mount": mount}})


@guard
def _plane(args: argparse.Namespace) -> int:
    return write_change(args, {"ground": {"plane": list(args.coefficients)}})


@guard
def _roi(args: argparse.Namespace) -> int:
    try:
        points = [[float(c) for c in p.split(",")] for p in args.points]
    except ValueError as exc:
        raise UsageError(f"roi: points must be X,Y pairs, got {args.points}") from exc
    if any(len(p) != 2 for p in points):
        raise UsageError(f"roi: points must be X,Y pairs, got {args.points}")
    return write_change(args, {"roi": points})

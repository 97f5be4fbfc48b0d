"""``mohe calibrate``: build or update a camera profile JSON one part at a time.

    mohe calibrate intrinsics cam.json frames/*.png --pattern 9x6 --square-m 0.025 --mount 1.5,5,0
    mohe calibrate import     cam.json opencv_calib.yaml --mount 1.5
    mohe calibrate markers    cam.json markers.csv --threshold-m 0.1
    mohe calibrate mount      cam.json --height-m 1.5 --pitch-deg 5 --roll-deg 0
    mohe calibrate plane      cam.json 0 0.995 0.0998 -1.5
    mohe calibrate roi        cam.json 0,720 0,400 1280,400 1280,720
    mohe calibrate walk       cam.json walk.csv --height-m 1.78 --hfov-deg 90 --image-size 1920x1080
    mohe calibrate auto       cam.json walk.mp4 --height-m 1.78 --overlay check.png
    mohe calibrate check      cam.json frame.png --overlay check.png

Each command changes its own part of PROFILE and keeps the rest. A profile needs both
intrinsics and a ground, so when PROFILE does not exist yet the missing part comes from
``--intrinsics FILE`` (OpenCV YAML/XML, ROS camera_info, a profile or a JSON with
image_size and intrinsics), ``--hfov-deg`` or ``--focal-mm`` with ``--sensor-width-mm``
(with ``--image-size``), and ``--mount HEIGHT[,PITCH[,ROLL]]``. ``--overlay OUT.png`` draws
the result on ``--frame IMAGE`` (a grey canvas without one) to check it at a glance.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from app.camera.store import load_profile, save_profile

Handler = Callable[[argparse.Namespace], int]

# argparse takes "-1.85e-02" (and "-5,720") for an option, since its own pattern for a
# negative number knows neither exponents nor X,Y pairs; plane coefficients and ROI points
# are such numbers.
_NEGATIVE_NUMBERS = re.compile(
    r"^-(\d+\.?\d*|\.\d+)(e[-+]?\d+)?(,[-+]?(\d+\.?\d*|\.\d+)(e[-+]?\d+)?)*$", re.IGNORECASE
)


def _accept_negative_numbers(parser: argparse.ArgumentParser) -> None:
    parser._negative_number_matcher = _NEGATIVE_NUMBERS


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``calibrate`` and its subcommands."""
    parser = subparsers.add_parser(
        "calibrate", help="calibrate a camera and write its profile JSON",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="part", required=True, metavar="PART")

    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("profile", type=Path, help="profile JSON to write (updated if it exists)")
    common.add_argument("--intrinsics", type=Path, metavar="FILE",
                        help="intrinsics for a new profile: OpenCV YAML/XML, ROS YAML or JSON")
    common.add_argument("--mount", metavar="H[,PITCH[,ROLL]]",
                        help="ground for a new profile: height m, pitch and roll degrees")
    lens = common.add_argument_group("intrinsics without a chessboard (square pixels, "
                                     "principal point at the centre, no distortion)")
    lens.add_argument("--hfov-deg", type=float, metavar="D", help="horizontal field of view")
    lens.add_argument("--focal-mm", type=float, metavar="F", help="lens focal length, mm "
                      "(with --sensor-width-mm)")
    lens.add_argument("--sensor-width-mm", type=float, metavar="W", help="sensor width, mm")
    lens.add_argument("--focal-px", type=float, metavar="F", help="focal length, pixels")
    lens.add_argument("--image-size", metavar="WxH", help="image size in pixels, e.g. 1920x1080")
    common.add_argument("--overlay", type=Path, metavar="OUT.png",
                        help="draw the calibration (1 m ground grid, horizon, ROI, markers, "
                        "observations) on --frame and write it here")
    common.add_argument("--frame", type=Path, metavar="IMAGE",
                        help="a frame of this camera for --overlay (else a grey canvas)")

    p = sub.add_parser("intrinsics", parents=[common], help="chessboard images or video")
    p.add_argument("sources", type=Path, nargs="+", help="image files and/or video files")
    p.add_argument("--pattern", default="9x6", help="inner corners, columns x rows (9x6)")
    p.add_argument("--square-m", type=float, default=0.025, help="square size, metres")
    p.add_argument("--every", type=int, default=1, help="use every n-th video frame")
    p.add_argument("--min-views", type=int, default=10, help="fewest usable views (10)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_intrinsics)

    p = sub.add_parser("import", parents=[common],
                       help="intrinsics from OpenCV or ROS files, or a field of view")
    p.add_argument("source", type=Path, nargs="?",
                   help="OpenCV FileStorage YAML/XML, ROS camera_info or JSON; leave out with "
                   "--hfov-deg, --focal-mm/--sensor-width-mm or --focal-px")
    p.set_defaults(func=_import)

    p = sub.add_parser("markers", parents=[common], help="ground from a u,v,x,z marker CSV")
    p.add_argument("csv", type=Path)
    p.add_argument("--threshold-m", type=float, default=0.1, help="homography RANSAC, metres")
    p.add_argument("--threshold-px", type=float, default=4.0, help="PnP RANSAC, pixels")
    p.add_argument("--force", action="store_true",
                   help="write the profile even when the fit looks poor")
    p.set_defaults(func=_markers)

    p = sub.add_parser("mount", parents=[common], help="ground from height, pitch, roll")
    p.add_argument("--height-m", type=float, required=True)
    p.add_argument("--pitch-deg", type=float, default=0.0, help="positive looks down")
    p.add_argument("--roll-deg", type=float, default=0.0)
    p.set_defaults(func=_mount)

    p = sub.add_parser("plane", parents=[common], help="ground plane a b c d, camera frame")
    p.add_argument("coefficients", type=float, nargs=4, metavar="COEF",
                   help="a b c d of a·x + b·y + c·z + d = 0 in camera coordinates (y down), m")
    p.set_defaults(func=_plane)

    p = sub.add_parser("roi", parents=[common], help="ROI polygon in undistorted pixels")
    p.add_argument("points", nargs="+", metavar="X,Y")
    p.set_defaults(func=_roi)

    from app.cli.calibrate_walk import register_walk

    register_walk(sub, common)
    for child in sub.choices.values():
        _accept_negative_numbers(child)


class _UsageError(Exception):
    pass


def _run(
    args: argparse.Namespace, change: dict[str, Any], note: str = "",
    observations: Any = None, frame: Any = None,
) -> int:
    """Merge ``change`` into the profile (or a new one), validate, save, report, and draw
    the ``--overlay`` (with ``observations``, an overlay.Observations, on ``frame`` when
    given and no --frame is)."""
    from app.camera.edit import ProfileChangeError, apply_change

    path: Path = args.profile
    data = _existing_or_new(args)
    missing = [k for k in ("image_size", "intrinsics", "ground") if k not in {**data, **change}]
    if missing:
        hint = ("--intrinsics FILE (or --hfov-deg D --image-size WxH)"
                if "ground" not in missing else "--mount HEIGHT[,PITCH,ROLL]")
        raise _UsageError(f"{path} does not exist yet and {missing} are not known; give {hint}")
    try:
        profile = apply_change(data, change).profile
    except ProfileChangeError as exc:
        raise _UsageError(str(exc)) from exc
    save_profile(profile, path)
    if note:
        print(note)
    print(f"wrote {path}")
    if getattr(args, "overlay", None) is not None:
        from app.cli.calibrate_walk import write_overlay

        write_overlay(args, profile, observations, frame)
    return 0


def _existing_or_new(args: argparse.Namespace) -> dict[str, Any]:
    """The profile's fields as JSON data: the existing file's, or those the options give."""
    path: Path = args.profile
    if path.exists():
        return load_profile(path).model_dump(mode="json", exclude_none=True)
    data: dict[str, Any] = {}
    if args.intrinsics is not None:
        data.update(_intrinsics_from_file(args.intrinsics))
    lens = _intrinsics_from_lens(args, data.get("image_size"))
    if lens is not None:
        data.update(lens)
    if args.mount is not None:
        data["ground"] = {"mount": _parse_mount(args.mount)}
    return data


def _intrinsics_from_lens(
    args: argparse.Namespace, image_size: Any = None
) -> dict[str, Any] | None:
    """image_size, intrinsics and distortion from --hfov-deg, --focal-mm with
    --sensor-width-mm, or --focal-px (None when none of them is given)."""
    from app.calibration.lens import (
        centred_k,
        focal_px_from_hfov,
        focal_px_from_mm,
        parse_image_size,
    )

    given = [n for n in ("hfov_deg", "focal_mm", "focal_px") if getattr(args, n, None) is not None]
    if not given:
        if getattr(args, "sensor_width_mm", None) is not None:
            raise _UsageError("--sensor-width-mm needs --focal-mm")
        return None
    if len(given) > 1:
        raise _UsageError("give one of --hfov-deg, --focal-mm (with --sensor-width-mm) and "
                          "--focal-px")
    if args.image_size is not None:
        size = parse_image_size(args.image_size)
    elif image_size is not None:
        size = (int(image_size[0]), int(image_size[1]))
    else:
        raise _UsageError(f"--{given[0].replace('_', '-')} needs --image-size WxH")
    if args.hfov_deg is not None:
        focal = focal_px_from_hfov(args.hfov_deg, size[0])
    elif args.focal_mm is not None:
        if args.sensor_width_mm is None:
            raise _UsageError("--focal-mm needs --sensor-width-mm (the sensor's width in mm)")
        focal = focal_px_from_mm(args.focal_mm, args.sensor_width_mm, size[0])
    else:
        focal = float(args.focal_px)
    section = _intrinsics_section(centred_k(focal, size), "none", [])
    section["image_size"] = list(size)
    return section


def _guard(func: Handler) -> Handler:
    """Turn user errors (bad input, failed fits) into a message and exit code 2."""
    from pydantic import ValidationError

    from app.core.errors import validation_detail

    def handler(args: argparse.Namespace) -> int:
        try:
            code = func(args)
        except ValidationError as exc:  # a ValueError too, but its text ends in a URL
            print(f"mohe calibrate {args.part}: {validation_detail(exc)}", file=sys.stderr)
            return 2
        except (_UsageError, ValueError, OSError) as exc:
            print(f"mohe calibrate {args.part}: {exc}", file=sys.stderr)
            return 2
        return code

    return handler


def _parse_mount(text: str) -> dict[str, float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError as exc:
        raise _UsageError(f"--mount: expected HEIGHT[,PITCH[,ROLL]], got {text!r}") from exc
    if not 1 <= len(values) <= 3:
        raise _UsageError(f"--mount: expected HEIGHT[,PITCH[,ROLL]], got {text!r}")
    values += [0.0] * (3 - len(values))
    return {"height_m": values[0], "pitch_deg": values[1], "roll_deg": values[2]}


def _intrinsics_section(K: Any, model: str, coefficients: Any) -> dict[str, Any]:
    import numpy as np

    K = np.asarray(K, dtype=float)
    if K[0, 1] == 0:
        intr: dict[str, Any] = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}
    else:
        intr = {"K": K.tolist()}
    return {
        "intrinsics": {k: float(v) if not isinstance(v, list) else v for k, v in intr.items()},
        "distortion": {"model": model, "coefficients": [float(c) for c in coefficients]},
    }


def _intrinsics_from_file(path: Path) -> dict[str, Any]:
    if path.suffix.lower() == ".json":
        return _intrinsics_from_json(path)
    from app.calibration.importers import read_intrinsics

    imported = read_intrinsics(path)
    section = _intrinsics_section(imported.K, imported.distortion_model, imported.coefficients)
    if imported.image_size is None:
        raise _UsageError(f"{path}: no image size in the file")
    section["image_size"] = list(imported.image_size)
    return section


def _intrinsics_from_json(path: Path) -> dict[str, Any]:
    """image_size, intrinsics and distortion of a profile, or of a JSON holding only those
    (a ground or anything else in it is neither needed nor checked)."""
    from pydantic import ValidationError

    from app.camera.profile import Distortion, Intrinsics
    from app.core.errors import validation_detail

    data = json.loads(path.read_text(encoding="utf-8"))
    if not isinstance(data, dict):
        raise _UsageError(f"{path}: expected a JSON object with image_size and intrinsics")
    missing = [k for k in ("image_size", "intrinsics") if k not in data]
    if missing:
        raise _UsageError(f"{path}: needs image_size and intrinsics; missing {missing}")
    size = data["image_size"]
    if (not isinstance(size, list) or len(size) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)):
        raise _UsageError(f"{path}: image_size must be [width, height] in pixels, got {size}")
    try:
        intrinsics = Intrinsics.model_validate(data["intrinsics"])
        distortion = Distortion.model_validate(data.get("distortion", {}))
    except ValidationError as exc:
        raise _UsageError(f"{path}: {validation_detail(exc)}") from exc
    return {"image_size": size,
            "intrinsics": intrinsics.model_dump(mode="json", exclude_none=True),
            "distortion": distortion.model_dump(mode="json")}


@_guard
def _intrinsics(args: argparse.Namespace) -> int:
    from app.calibration.chessboard import calibrate_chessboard

    try:
        cols, rows = (int(v) for v in args.pattern.lower().split("x"))
    except ValueError as exc:
        raise _UsageError(f"--pattern: expected COLSxROWS, got {args.pattern!r}") from exc
    result = calibrate_chessboard(
        args.sources, pattern=(cols, rows), square_m=args.square_m, every=args.every,
        min_views=args.min_views, progress=not args.quiet,
    )
    change = _intrinsics_section(result.K, "plumb_bob", result.coefficients)
    change["image_size"] = list(result.image_size)
    note = (f"RMS reprojection error {result.rms_px:.3f} px over {result.views_used} views "
            f"({result.views_seen} frames read)")
    return _run(args, change, note)


@_guard
def _import(args: argparse.Namespace) -> int:
    if args.source is not None:
        return _run(args, _intrinsics_from_file(args.source))
    existing = args.profile.exists()
    size = None
    if existing:
        size = load_profile(args.profile).image_size
    lens = _intrinsics_from_lens(args, size)
    if lens is None:
        raise _UsageError("give a SOURCE file, or --hfov-deg D, --focal-mm F with "
                          "--sensor-width-mm W, or --focal-px F (with --image-size WxH)")
    focal = lens["intrinsics"]["fx"]
    return _run(args, lens, f"focal length {focal:.1f} px for {lens['image_size'][0]} px wide")


@_guard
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
    data = _existing_or_new(args)
    if "intrinsics" not in data:
        raise _UsageError(f"{args.profile} does not exist yet and its intrinsics are not known; "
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
    return _run(args, change)


@_guard
def _mount(args: argparse.Namespace) -> int:
    mount = {"height_m": args.height_m, "pitch_deg": args.pitch_deg, "roll_deg": args.roll_deg}
    return _run(args, {"ground": {"mount": mount}})


@_guard
def _plane(args: argparse.Namespace) -> int:
    return _run(args, {"ground": {"plane": list(args.coefficients)}})


@_guard
def _roi(args: argparse.Namespace) -> int:
    try:
        points = [[float(c) for c in p.split(",")] for p in args.points]
    except ValueError as exc:
        raise _UsageError(f"roi: points must be X,Y pairs, got {args.points}") from exc
    if any(len(p) != 2 for p in points):
        raise _UsageError(f"roi: points must be X,Y pairs, got {args.points}")
    return _run(args, {"roi": points})

"""``mohe calibrate``: build or update a camera profile JSON one part at a time.

    mohe calibrate intrinsics cam.json frames/*.png --pattern 9x6 --square-m 0.025 --mount 1.5,5,0
    mohe calibrate import     cam.json opencv_calib.yaml --mount 1.5
    mohe calibrate markers    cam.json markers.csv --threshold-m 0.1
    mohe calibrate mount      cam.json --height-m 1.5 --pitch-deg 5 --roll-deg 0
    mohe calibrate plane      cam.json 0 0.995 0.0998 -1.5
    mohe calibrate roi        cam.json 0,720 0,400 1280,400 1280,720

Each command changes its own part of PROFILE and keeps the rest. A profile needs both
intrinsics and a ground, so when PROFILE does not exist yet the missing part comes from
``--intrinsics FILE`` (OpenCV YAML/XML, ROS camera_info or another profile) or
``--mount HEIGHT[,PITCH[,ROLL]]``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from app.calibration.store import load_profile, save_profile

Handler = Callable[[argparse.Namespace], int]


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

    p = sub.add_parser("intrinsics", parents=[common], help="chessboard images or video")
    p.add_argument("sources", type=Path, nargs="+", help="image files and/or video files")
    p.add_argument("--pattern", default="9x6", help="inner corners, columns x rows (9x6)")
    p.add_argument("--square-m", type=float, default=0.025, help="square size, metres")
    p.add_argument("--every", type=int, default=1, help="use every n-th video frame")
    p.add_argument("--min-views", type=int, default=10, help="fewest usable views (10)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_intrinsics)

    p = sub.add_parser("import", parents=[common], help="intrinsics from OpenCV or ROS files")
    p.add_argument("source", type=Path, help="OpenCV FileStorage YAML/XML or ROS camera_info")
    p.set_defaults(func=_import)

    p = sub.add_parser("markers", parents=[common], help="ground from a u,v,x,z marker CSV")
    p.add_argument("csv", type=Path)
    p.add_argument("--threshold-m", type=float, default=0.1, help="homography RANSAC, metres")
    p.add_argument("--threshold-px", type=float, default=4.0, help="PnP RANSAC, pixels")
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


class _UsageError(Exception):
    pass


def _run(args: argparse.Namespace, change: dict[str, Any], note: str = "") -> int:
    """Merge ``change`` into the profile (or a new one), validate, save, report."""
    from pydantic import ValidationError

    from app.geometry.profile import CameraProfile

    path: Path = args.profile
    if path.exists():
        data = load_profile(path).model_dump(mode="json", exclude_none=True)
    else:
        data = {}
        if args.intrinsics is not None:
            data.update(_intrinsics_from_file(args.intrinsics))
        if args.mount is not None:
            data["ground"] = {"mount": _parse_mount(args.mount)}
    data.update(change)
    missing = [k for k in ("image_size", "intrinsics", "ground") if k not in data]
    if missing:
        hint = "--intrinsics FILE" if "ground" not in missing else "--mount HEIGHT[,PITCH,ROLL]"
        raise _UsageError(f"{path} does not exist yet and {missing} are not known; give {hint}")
    try:
        profile = CameraProfile.model_validate(data)
    except ValidationError as exc:
        raise _UsageError(str(exc)) from exc
    save_profile(profile, path)
    if note:
        print(note)
    print(f"wrote {path}")
    return 0


def _guard(func: Handler) -> Handler:
    """Turn user errors (bad input, failed fits) into a message and exit code 2."""

    def handler(args: argparse.Namespace) -> int:
        try:
            code = func(args)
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

        other = load_profile(path).model_dump(mode="json", exclude_none=True)
        return {k: other[k] for k in ("image_size", "intrinsics", "distortion")}
    from app.calibration.importers import read_intrinsics

    imported = read_intrinsics(path)
    section = _intrinsics_section(imported.K, imported.distortion_model, imported.coefficients)
    if imported.image_size is None:
        raise _UsageError(f"{path}: no image size in the file")
    section["image_size"] = list(imported.image_size)
    return section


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
    return _run(args, _intrinsics_from_file(args.source))


@_guard
def _markers(args: argparse.Namespace) -> int:
    import numpy as np

    from app.calibration.markers import format_marker_report, read_marker_csv
    from app.geometry.fitting import fit_markers

    pixels, ground = read_marker_csv(args.csv)
    change = {"ground": {
        "markers": [{"u": u, "v": v, "x": x, "z": z}
                    for (u, v), (x, z) in zip(pixels.tolist(), ground.tolist(), strict=True)],
        "ransac_threshold_m": args.threshold_m, "pnp_threshold_px": args.threshold_px,
    }}
    status = _run(args, change)
    geometry = load_profile(args.profile).geometry()
    fit = fit_markers(pixels, ground, geometry.K, geometry.distortion_model, geometry.distortion,
                      threshold_m=args.threshold_m, threshold_px=args.threshold_px)
    print(format_marker_report(fit, np.asarray(pixels), np.asarray(ground)))
    return status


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

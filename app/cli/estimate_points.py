"""``mohe estimate --points CSV``: heights of clicked head/foot pairs, no detector.

One JSON object per CSV row (``--json``) or a table: height_m and its σ parts, distance_m,
ground_xz_m and the reason when a pair cannot be measured. ``--camera`` takes a camera id
(a profile in the calibrations folder) or the path of a profile file.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from app.camera.profile import CameraProfile


def camera_profile(camera: str | None, folder: Path, default: str | None) -> CameraProfile:
    """The profile for ``--camera``: a ``*.json`` file path, else an id in ``folder``
    (default: ``default``, or the folder's only profile), without loading any detector.
    ValueError says what to give."""
    from app.pipeline.camera_registry import load_entry

    if camera is not None and camera.endswith(".json"):
        path = Path(camera)
        if not path.is_file():
            raise ValueError(f"--camera {camera!r}: no such profile file")
    else:
        if not folder.is_dir():
            raise ValueError(f"profiles folder {str(folder)!r} does not exist (--calibrations)")
        ids = sorted(p.stem for p in folder.glob("*.json"))
        wanted = camera or default or (ids[0] if len(ids) == 1 else None)
        if wanted is None or wanted not in ids:
            raise ValueError(f"choose --camera from {', '.join(ids) or '(none)'} (profiles in "
                             f"{folder}) or give a profile file path")
        path = folder / f"{wanted}.json"
    entry = load_entry(path)
    if entry.profile is None:
        raise ValueError(f"camera profile {path} is invalid: {entry.error}")
    return entry.profile


def run_points(args: argparse.Namespace) -> int:
    """The --points path of `mohe estimate`; returns the exit code."""
    from pydantic import ValidationError

    from app.calibration.observations import read_points_csv
    from app.core.config import Settings
    from app.core.errors import MoheError, validation_detail
    from app.pipeline.points import measure_points
    from app.pipeline.result_json import points_to_dict

    if args.images:
        print("mohe: give either images or --points, not both", file=sys.stderr)
        return 2
    if args.url:
        print("mohe: --points is measured in process; against a server use POST /measure",
              file=sys.stderr)
        return 2
    settings = Settings()
    try:
        profile = camera_profile(args.camera, args.calibrations or settings.calibrations,
                                 settings.default_camera)
        table = read_points_csv(args.points)
        body = points_to_dict(profile.id or "adhoc", measure_points(
            profile, table.head_px, table.foot_px, method=args.method or "auto"))
    except ValidationError as exc:
        print(f"mohe: {validation_detail(exc)}", file=sys.stderr)
        return 2
    except MoheError as exc:
        print(f"mohe: {exc.detail}", file=sys.stderr)
        return 2
    except (ValueError, OSError) as exc:
        print(f"mohe: {exc}", file=sys.stderr)
        return 2
    method = body["method"]
    for row, obj in enumerate(body["objects"], start=2):
        if args.json:
            print(json.dumps({"row": row, **obj}))
            continue
        if obj["height_m"] is None:
            print(f"row {row}: {obj['reason']}")
        else:
            print(f"row {row}: height {obj['height_m']:.3f} ± {obj['height_sigma_m']:.3f} m "
                  f"(pixel {obj['height_sigma_pixel_m']:.3f}, calibration "
                  f"{obj['height_sigma_calibration_m']:.3f}), distance {obj['distance_m']:.2f} m "
                  f"[{method}]")
    return 0

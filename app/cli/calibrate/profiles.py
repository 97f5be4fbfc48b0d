"""Writing a camera profile from the command line: the one change path every ``mohe
calibrate`` command takes (`apply_change`), the usage errors they report, and where a new
profile's intrinsics and ground come from (a file, a lens, ``--mount``)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from app.camera.store import load_profile, save_profile
from app.core.types import U8

if TYPE_CHECKING:
    from app.calibration.overlay import Observations
    from app.camera.profile import CameraProfile

Handler = Callable[[argparse.Namespace], int]


class UsageError(Exception):
    """A command's input is wrong: the message says what to give instead (exit code 2)."""


def write_change(
    args: argparse.Namespace, change: dict[str, Any], note: str = "",
    observations: Any = None, frame: Any = None,
) -> int:
    """Merge ``change`` into the profile (or a new one), validate, save, report, and draw
    the ``--overlay`` (with ``observations``, an overlay.Observations, on ``frame`` when
    given and no --frame is)."""
    from app.camera.edit import ProfileChangeError, apply_change

    path: Path = args.profile
    data = existing_or_new(args)
    missing = [k for k in ("image_size", "intrinsics", "ground") if k not in {**data, **change}]
    if missing:
        hint = ("--intrinsics FILE (or --hfov-deg D --image-size WxH)"
                if "ground" not in missing else "--mount HEIGHT[,PITCH,ROLL]")
        raise UsageError(f"{path} does not exist yet and {missing} are not known; give {hint}")
    try:
        profile = apply_change(data, change).profile
    except ProfileChangeError as exc:
        raise UsageError(str(exc)) from exc
    save_profile(profile, path)
    if note:
        print(note)
    print(f"wrote {path}")
    if getattr(args, "overlay", None) is not None:
        write_overlay(args, profile, observations, frame)
    return 0


def existing_or_new(args: argparse.Namespace) -> dict[str, Any]:
    """The profile's fields as JSON data: the existing file's, or those the options give."""
    path: Path = args.profile
    if path.exists():
        return load_profile(path).model_dump(mode="json", exclude_none=True)
    data: dict[str, Any] = {}
    if args.intrinsics is not None:
        data.update(intrinsics_from_file(args.intrinsics))
    lens = intrinsics_from_lens(args, data.get("image_size"))
    if lens is not None:
        data.update(lens)
    if args.mount is not None:
        data["ground"] = {"mount": parse_mount(args.mount)}
    return data


def intrinsics_from_lens(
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
            raise UsageError("--sensor-width-mm needs --focal-mm")
        return None
    if len(given) > 1:
        raise UsageError("give one of --hfov-deg, --focal-mm (with --sensor-width-mm) and "
                          "--focal-px")
    if args.image_size is not None:
        size = parse_image_size(args.image_size)
    elif image_size is not None:
        size = (int(image_size[0]), int(image_size[1]))
    else:
        raise UsageError(f"--{given[0].replace('_', '-')} needs --image-size WxH")
    if args.hfov_deg is not None:
        focal = focal_px_from_hfov(args.hfov_deg, size[0])
    elif args.focal_mm is not None:
        if args.sensor_width_mm is None:
            raise UsageError("--focal-mm needs --sensor-width-mm (the sensor's width in mm)")
        focal = focal_px_from_mm(args.focal_mm, args.sensor_width_mm, size[0])
    else:
        focal = float(args.focal_px)
    section = intrinsics_section(centred_k(focal, size), "none", [])
    section["image_size"] = list(size)
    return section


def guard(func: Handler) -> Handler:
    """Turn user errors (bad input, failed fits) into a message and exit code 2."""
    from pydantic import ValidationError

    from app.core.errors import validation_detail

    def handler(args: argparse.Namespace) -> int:
        try:
            code = func(args)
        except ValidationError as exc:  # a ValueError too, but its text ends in a URL
            print(f"mohe calibrate {args.part}: {validation_detail(exc)}", file=sys.stderr)
            return 2
        except (UsageError, ValueError, OSError) as exc:
            print(f"mohe calibrate {args.part}: {exc}", file=sys.stderr)
            return 2
        return code

    return handler


def parse_mount(text: str) -> dict[str, float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError as exc:
        raise UsageError(f"--mount: expected HEIGHT[,PITCH[,ROLL]], got {text!r}") from exc
    if not 1 <= len(values) <= 3:
        raise UsageError(f"--mount: expected HEIGHT[,PITCH[,ROLL]], got {text!r}")
    values += [0.0] * (3 - len(values))
    return {"height_m": values[0], "pitch_deg": values[1], "roll_deg": values[2]}


def intrinsics_section(K: Any, model: str, coefficients: Any) -> dict[str, Any]:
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


def intrinsics_from_file(path: Path) -> dict[str, Any]:
    if path.suffix.lower() == ".json":
        return intrinsics_from_json(path)
    from app.calibration.importers import read_intrinsics

    imported = read_intrinsics(path)
    section = intrinsics_section(imported.K, imported.distortion_model, imported.coefficients)
    if imported.image_size is None:
        raise UsageError(f"{path}: no image size in the file")
    section["image_size"] = list(imported.image_size)
    return section


def intrinsics_from_json(path: Path) -> dict[str, Any]:
    """image_size, intrinsics and distortion of a profile, or of a JSON holding only those
    (a ground or anything else in it is neither needed nor checked)."""
    from pydantic import ValidationError

    from app.camera.profile import Distortion, Intrinsics
    from app.core.errors import validation_detail

    data = json.loads(path.read_text(encoding="utf-8"))
    if not isinstance(data, dict):
        raise UsageError(f"{path}: expected a JSON object with image_size and intrinsics")
    missing = [k for k in ("image_size", "intrinsics") if k not in data]
    if missing:
        raise UsageError(f"{path}: needs image_size and intrinsics; missing {missing}")
    size = data["image_size"]
    if (not isinstance(size, list) or len(size) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)):
        raise UsageError(f"{path}: image_size must be [width, height] in pixels, got {size}")
    try:
        intrinsics = Intrinsics.model_validate(data["intrinsics"])
        distortion = Distortion.model_validate(data.get("distortion", {}))
    except ValidationError as exc:
        raise UsageError(f"{path}: {validation_detail(exc)}") from exc
    return {"image_size": size,
            "intrinsics": intrinsics.model_dump(mode="json", exclude_none=True),
            "distortion": distortion.model_dump(mode="json")}


def read_image(path: Path) -> U8:
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise UsageError(f"{path}: not an image OpenCV can read")
    return np.asarray(image, dtype=np.uint8)


def write_overlay(
    args: argparse.Namespace,
    profile: CameraProfile,
    observations: Observations | None = None,
    frame: U8 | None = None,
) -> None:
    """Draw ``profile`` on --frame (else ``frame``, else a grey canvas) to --overlay."""
    import cv2

    from app.calibration.overlay import draw_calibration_overlay

    geometry = profile.geometry()
    if getattr(args, "frame", None) is not None:
        frame = read_image(args.frame)
    if frame is None:
        w, h = profile.image_size
        frame = np.full((h, w, 3), 96, np.uint8)
    g = profile.ground
    markers = None
    if g.markers is not None:
        markers = (np.array([[m.u, m.v] for m in g.markers]),
                   np.array([[m.x, m.z] for m in g.markers]))
    title = profile.id or args.profile.stem
    if geometry.pose is not None:
        # OpenCV's Hershey fonts have no degree sign.
        title += (f": {geometry.pose.height_m:.2f} m up, pitch {geometry.pose.pitch_deg:.1f} deg, "
                  f"roll {geometry.pose.roll_deg:.1f} deg, f {geometry.K[0, 0]:.0f} px")
    image = draw_calibration_overlay(frame, geometry, markers=markers,
                                     observations=observations, title=title)
    args.overlay.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(args.overlay), image):
        raise UsageError(f"--overlay: cannot write {args.overlay}")
    print(f"wrote {args.overlay}")



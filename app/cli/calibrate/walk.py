"""``mohe calibrate walk|auto|check``: a camera from people walking through the scene.

    mohe calibrate walk  cam.json walk.csv --height-m 1.78 --image-size 1920x1080
    mohe calibrate auto  cam.json walk.mp4 --height-m 1.78 --overlay check.png
    mohe calibrate check cam.json frame.png --overlay check.png

``walk`` fits the camera's height, pitch and roll (and its focal length when no intrinsics
are known) to head/foot pixel pairs; ``auto`` finds the pairs itself with the detector and
tracker in a video or frames; ``check`` draws a profile on a frame. The intrinsics come
from ``--intrinsics``, ``--hfov-deg``, ``--focal-mm`` with ``--sensor-width-mm`` or
``--focal-px``, else from the existing profile, else the focal length is fitted
(``--fit-focal`` fits it even when the profile has one).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from app.cli.calibrate.profiles import (
    UsageError,
    existing_or_new,
    guard,
    intrinsics_from_file,
    intrinsics_from_lens,
    intrinsics_section,
    read_image,
    write_change,
    write_overlay,
)
from app.core.types import F64, U8

if TYPE_CHECKING:
    from app.calibration.auto import AutoOptions, Collected
    from app.calibration.walk import HeightPrior
    from app.camera.profile import CameraProfile
    from app.geometry.camera import DistortionModel

_IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".webp", ".tif", ".tiff"})


def register_walk(
    sub: argparse._SubParsersAction[argparse.ArgumentParser], common: argparse.ArgumentParser
) -> None:
    """Add ``walk``, ``auto`` and ``check`` to ``mohe calibrate``."""
    fit_options = argparse.ArgumentParser(add_help=False)
    fit_options.add_argument("--height-m", type=float, metavar="H",
                             help="the reference walker's height, metres (every observation)")
    fit_options.add_argument("--prior", metavar="MEAN,SIGMA",
                             help="height prior in metres when no height is known "
                             "(default: person 1.70,0.07; car 1.50,0.10)")
    fit_options.add_argument("--fit-focal", action="store_true",
                             help="fit the focal length even when the profile has one")
    fit_options.add_argument("--sigma-px", type=float, default=1.5,
                             help="expected noise of a head or foot pixel (1.5)")
    fit_options.add_argument("--quiet", action="store_true",
                             help="no progress bar or progress lines on stderr")

    p = sub.add_parser("walk", parents=[common, fit_options],
                       help="camera from head/foot pixel pairs (CSV)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("points", type=Path,
                   help="CSV with head_u,head_v,foot_u,foot_v[,height_m][,track], raw pixels")
    p.set_defaults(func=guard(_walk))

    p = sub.add_parser("auto", parents=[common, fit_options],
                       help="camera from people (or cars) the detector finds in a video",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sources", type=Path, nargs="+",
                   help="video files, image files or folders of frames")
    p.add_argument("--classes", default="person",
                   help="COCO classes to use, comma-separated, each with its prior (person)")
    p.add_argument("--min-confidence", type=float, default=0.5,
                   help="least detector confidence of a box used (0.5)")
    p.add_argument("--min-aspect", type=float, metavar="R",
                   help="a fixed least height/width of a person box, to keep upright people "
                   "only (default: 80 %% of each walker's own median, at least 1)")
    p.add_argument("--every", type=int, default=1, help="use every n-th video frame")
    p.add_argument("--input-mode", choices=("guided", "fixed", "native", "tiles"),
                   help="detector input (default: the profile's detector.input_mode, else "
                   "tiles; a calibration session sees what its camera runs)")
    p.add_argument("--model", type=Path, help="ONNX detector (MOHE_MODEL)")
    p.add_argument("--save-points", type=Path, metavar="CSV",
                   help="write the observations used, for `calibrate walk`")
    p.set_defaults(func=guard(_auto))

    p = sub.add_parser("check", help="draw a profile on a frame to check it",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("profile", type=Path, help="profile JSON")
    p.add_argument("image", type=Path, help="a frame of this camera")
    p.add_argument("--overlay", type=Path, required=True, metavar="OUT.png")
    p.add_argument("--points", type=Path, metavar="CSV",
                   help="head/foot pairs to measure and draw (head_u,head_v,foot_u,foot_v)")
    p.set_defaults(func=guard(_check))


def _parse_prior(text: str | None, default: HeightPrior) -> HeightPrior:
    from app.calibration.walk import HeightPrior

    if text is None:
        return default
    try:
        mean, sigma = (float(v) for v in text.split(","))
        return HeightPrior(mean, sigma)
    except ValueError as exc:
        raise UsageError(f"--prior: expected MEAN,SIGMA in metres (e.g. 1.70,0.07), got {text!r}; "
                     f"{exc}") from exc


def _camera_inputs(
    args: argparse.Namespace, frame_size: tuple[int, int] | None
) -> tuple[dict[str, Any], tuple[int, int], dict[str, Any] | None, tuple[str, ...]]:
    """(profile data so far, image size, known intrinsics section or None = fit f, the
    parameters an earlier walk fitted when the section is the profile's own)."""
    from app.calibration.lens import parse_image_size
    data = existing_or_new(args)
    section: dict[str, Any] | None = None
    fitted: tuple[str, ...] = ()
    if args.intrinsics is not None:
        section = intrinsics_from_file(args.intrinsics)
    size_hint = data.get("image_size") or (list(frame_size) if frame_size else None)
    if section is None:
        section = intrinsics_from_lens(args, size_hint)
    if section is None and "intrinsics" in data:
        section = {k: data[k] for k in ("image_size", "intrinsics", "distortion") if k in data}
        fitted = tuple((data.get("calibration") or {}).get("parameters") or ())
    if section is not None:
        size = (int(section["image_size"][0]), int(section["image_size"][1]))
    elif args.image_size is not None:
        size = parse_image_size(args.image_size)
    elif size_hint is not None:
        size = (int(size_hint[0]), int(size_hint[1]))
    else:
        raise UsageError("the image size is not known: give --image-size WxH (or --frame)")
    if frame_size is not None and frame_size != size:
        raise UsageError(f"the frames are {frame_size[0]}x{frame_size[1]} but the camera's image "
                     f"is {size[0]}x{size[1]}")
    return data, size, section, fitted


def _progress_line(args: argparse.Namespace) -> Callable[[str], None] | None:
    """Progress lines of a long fit on stderr (plain lines: they read well in a log too)."""
    if getattr(args, "quiet", False):
        return None

    def tell(line: str) -> None:
        print(f"mohe calibrate {args.part}: {line}", file=sys.stderr, flush=True)

    return tell


def _fit_and_write(
    args: argparse.Namespace,
    head_px: F64,
    foot_px: F64,
    *,
    frame_size: tuple[int, int] | None,
    heights: F64 | None,
    track: Sequence[str] | None,
    priors: Sequence[HeightPrior] | HeightPrior,
    weight: F64 | None = None,
    frame: U8 | None = None,
    method: str = "walk",
    found: Collected | None = None,
    options: AutoOptions | None = None,
) -> int:
    """Fit, print the report, write the profile (mount, covariance and intrinsics when
    fitted) and the overlay. ``found`` (with its ``options``): observations ``auto``
    collected, fitted as a calibration session fits them."""
    from app.calibration.auto import fit_collected
    from app.calibration.overlay import Observations
    from app.calibration.plan import fitted_change, frame_lines, lens_plan
    from app.calibration.walk import PRIORS, fit_walk
    from app.camera.profile import Distortion, Intrinsics
    from app.cli.calibrate.report import format_walk_report
    _, size, section, fitted = _camera_inputs(args, frame_size)
    K: F64 | None = None
    distortion: tuple[DistortionModel, list[float]] | None = None
    if section is not None:
        K = Intrinsics.model_validate(section["intrinsics"]).matrix()
        lens = Distortion.model_validate(section.get("distortion", {}))
        distortion = (lens.model, list(lens.coefficients))
    # The rule a calibration session follows too (app.calibration.plan).
    plan = lens_plan(K, distortion, fitted, fit_focal=args.fit_focal,
                     measured=args.intrinsics is not None)
    lines = frame_lines(frame, size)
    progress = _progress_line(args)
    if found is not None:
        assert options is not None
        prior = None if args.prior is None else _parse_prior(args.prior, PRIORS["person"])
        fit = fit_collected(
            found, options, image_size=size, K=plan.K, distortion=plan.distortion,
            fit_k1=plan.fit_k1, lines=lines, height_m=args.height_m, prior=prior,
            sigma_px=args.sigma_px, style="cli", progress=progress)
    else:
        fit = fit_walk(head_px, foot_px, size, height_m=heights, track=track, prior=priors,
                       K=plan.K, distortion=plan.distortion, fit_k1=plan.fit_k1, lines=lines,
                       sigma_px=args.sigma_px, weight=weight, progress=progress)
    if lines:
        print(f"{len(lines)} straight edges in the frame: {fit.lines_used} constrain the lens "
              f"k1, {fit.plumb_edges_used} plumb ones the pitch and roll")
    print(format_walk_report(fit, size))
    change = fitted_change(fit, size, method)
    if not (fit.focal_fitted or fit.k1 is not None) and section is not None:
        change.update(section)
    observations = Observations(head_px, foot_px, fit.measured_height_m, fit.inlier)
    return write_change(args, change, observations=observations, frame=frame)


def _walk(args: argparse.Namespace) -> int:
    from app.calibration.observations import read_points_csv
    from app.calibration.walk import PRIORS

    table = read_points_csv(args.points)
    heights = (np.full(len(table), args.height_m) if args.height_m is not None
               else table.height_m)
    frame = read_image(args.frame) if args.frame is not None else None
    frame_size = (frame.shape[1], frame.shape[0]) if frame is not None else None
    track = None if table.track is None else [str(t) for t in table.track]
    return _fit_and_write(args, table.head_px, table.foot_px, frame_size=frame_size,
                          heights=heights, track=track,
                          priors=_parse_prior(args.prior, PRIORS["person"]), frame=frame)


def _expand_sources(sources: Sequence[Path]) -> list[Path]:
    out: list[Path] = []
    for src in sources:
        if src.is_dir():
            frames = sorted(p for p in src.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES)
            if not frames:
                raise UsageError(f"{src}: a folder without image files")
            out.extend(frames)
        elif not src.exists():
            raise UsageError(f"{src}: no such file")
        else:
            out.append(src)
    return out


def _detection_profile(
    args: argparse.Namespace, classes: Sequence[str], frame_size: tuple[int, int]
) -> CameraProfile:
    """The profile frames are detected with: the existing one, else a stand-in with the
    given intrinsics (else a 60° field of view) and mount (else a nominal one), run in
    tiles (which need neither)."""
    from app.calibration.lens import centred_k, focal_px_from_hfov
    from app.camera.profile import CameraProfile
    if args.profile.exists():
        from app.camera.store import load_profile

        return load_profile(args.profile)
    data = existing_or_new(args)
    data.setdefault("image_size", list(frame_size))
    if "intrinsics" not in data:
        size = (int(data["image_size"][0]), int(data["image_size"][1]))
        data.update(intrinsics_section(centred_k(focal_px_from_hfov(60.0, size[0]), size),
                                        "none", []))
    data.setdefault("ground", {"mount": {"height_m": 3.0, "pitch_deg": 10.0, "roll_deg": 0.0}})
    data["classes"] = list(classes)
    data["detector"] = {"input_mode": "tiles"}
    return CameraProfile.model_validate(data)


def _auto(args: argparse.Namespace) -> int:
    from app.calibration.auto import AutoOptions, collect_observations, detector_boxes
    from app.calibration.chessboard import count_frames, iter_frames
    from app.calibration.observations import PointTable, write_points_csv
    from app.calibration.progress import progress_bar
    from app.calibration.walk import PRIORS
    from app.core.config import Settings
    from app.detection.types import Detections
    from app.pipeline.detector_sessions import DetectorSpec, detector_spec, load_detector

    classes = tuple(c.strip() for c in args.classes.split(",") if c.strip())
    unknown = [c for c in classes if c not in PRIORS]
    if not classes or unknown:
        raise UsageError(f"--classes: a height prior is known for {', '.join(PRIORS)}; got "
                     f"{args.classes!r}")
    if args.every < 1:
        raise UsageError(f"--every must be >= 1, got {args.every}")
    if args.min_aspect is not None and not 0 < args.min_aspect <= 10:
        raise UsageError(f"--min-aspect must lie in (0, 10], got {args.min_aspect}")
    sources = _expand_sources(args.sources)
    settings = Settings()
    detect: Callable[[U8], Detections] | None = None

    def run(image: U8) -> Detections:
        # The frames are run as the service runs them for this camera, so a calibration
        # session fed the same frames keeps the same boxes.
        nonlocal detect
        if detect is None:
            profile = _detection_profile(args, classes, (image.shape[1], image.shape[0]))
            spec = detector_spec(profile, settings.model)
            if args.model is not None:
                spec = DetectorSpec(args.model, spec.input_size)
            try:
                detector = load_detector(spec, settings)
            except FileNotFoundError as exc:
                raise UsageError(str(exc)) from exc
            settings_of = profile.detector
            mode = args.input_mode or (settings_of.input_mode if settings_of else None)
            detect = detector_boxes(detector, profile, input_mode=mode or "tiles",
                                    classes=classes)
        return detect(image)

    options = AutoOptions(classes=classes, min_confidence=args.min_confidence,
                          min_person_aspect=args.min_aspect)
    with progress_bar(count_frames(sources, args.every), "frames",
                      enabled=not args.quiet) as bar:
        found = collect_observations(iter_frames(sources, args.every), run, options,
                                     on_frame=bar.update)
    print(found.summary(classes))
    if args.save_points is not None:
        write_points_csv(args.save_points, PointTable(
            found.head_px, found.foot_px, None, np.array(found.track)))
        print(f"wrote {args.save_points}")
    heights = None if args.height_m is None else np.full(len(found.track), args.height_m)
    priors: Sequence[HeightPrior] | HeightPrior = (
        _parse_prior(args.prior, PRIORS["person"]) if args.prior is not None
        else [PRIORS[label] for label in found.label])
    return _fit_and_write(args, found.head_px, found.foot_px, frame_size=found.image_size,
                          heights=heights, track=found.track, priors=priors,
                          weight=found.weight, frame=found.example, method="auto",
                          found=found, options=options)


def _check(args: argparse.Namespace) -> int:
    from app.calibration.observations import read_points_csv
    from app.calibration.overlay import Observations
    from app.camera.store import load_profile
    from app.geometry.henet import estimate_heights_from_points

    profile = load_profile(args.profile)
    frame = read_image(args.image)
    observations = None
    if args.points is not None:
        table = read_points_csv(args.points)
        geometry = profile.geometry()
        h, w = frame.shape[:2]
        if (w, h) != tuple(profile.image_size):
            geometry = geometry.scaled_to(w, h)
        est = estimate_heights_from_points(table.foot_px, table.head_px, geometry)
        observations = Observations(table.head_px, table.foot_px, est.height_m,
                                    np.isfinite(est.height_m))
        for i, (height, reason) in enumerate(zip(est.height_m, est.reason, strict=True)):
            print(f"row {i + 2}: " + (f"{height:.3f} m" if reason is None else reason))
    args.frame = None
    write_overlay(args, profile, observations, frame)
    return 0


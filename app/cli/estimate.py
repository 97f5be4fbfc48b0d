"""`mohe estimate IMAGE…`: heights of the objects in images, in process or via a server."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("estimate", help="measure the objects in images (no server needed)")
    p.add_argument("images", nargs="+", type=Path, help="JPEG/PNG/WebP/BMP files")
    p.add_argument("--camera", help="camera id (profile file stem); default: the only or "
                   "MOHE_DEFAULT_CAMERA")
    p.add_argument("--calibrations", type=Path, help="profiles folder (MOHE_CALIBRATIONS)")
    p.add_argument("--model", type=Path, help="ONNX model (MOHE_MODEL)")
    p.add_argument("--conf", type=float, help="confidence threshold c0")
    p.add_argument("--classes", help="comma-separated COCO class names")
    p.add_argument("--method", choices=("auto", "mohe", "vertical"), default="auto")
    p.add_argument("--input-mode", choices=("fixed", "native", "tiles"))
    p.add_argument("--annotate", type=Path, metavar="OUT",
                   help="write the annotated JPEG (a folder when several images are given)")
    p.add_argument("--json", action="store_true",
                   help="one /estimate response object per image, one per line")
    p.add_argument("--url", help="use a running server instead, e.g. http://127.0.0.1:8000")
    p.add_argument("--api-key", help="API key for --url (or MOHE_API_KEY)")
    p.set_defaults(func=run)


def _annotate_path(out: Path, image: Path, many: bool) -> Path:
    if many or out.is_dir():
        out.mkdir(parents=True, exist_ok=True)
        return out / f"{image.stem}.annotated.jpg"
    return out


def _print_table(image: Path, body: dict[str, Any]) -> None:
    frame = body["frame"]
    print(f"{image}  camera={body['camera']}  {frame['width']}x{frame['height']}  "
          f"method={body['method']}  {body['timings_ms']['total']:.1f} ms")
    if not body["objects"]:
        print("  (no objects)")
    for obj in body["objects"]:
        height = "-" if obj["height_m"] is None else f"{obj['height_m']:.3f} m"
        sigma = "" if obj["height_sigma_m"] is None else f" ± {obj['height_sigma_m']:.3f}"
        dist = "-" if obj["distance_m"] is None else f"{obj['distance_m']:.2f} m"
        why = f"  ({obj['reason']})" if obj["reason"] else ""
        print(f"  {obj['label']:<14} conf {obj['confidence']:.2f}  height {height}{sigma}  "
              f"distance {dist}{why}")


def _options(args: argparse.Namespace) -> dict[str, Any]:
    return {"conf": args.conf, "classes": args.classes, "method": args.method,
            "input_mode": args.input_mode}


def _remote(args: argparse.Namespace) -> int:
    import os

    from app.client import MoheAPIError, MoheClient

    key = args.api_key or os.environ.get("MOHE_API_KEY")
    many = len(args.images) > 1
    code = 0
    with MoheClient(args.url, api_key=key) as client:
        for image in args.images:
            try:
                if args.annotate is not None:
                    jpeg, body = client.estimate_annotated(image, camera=args.camera,
                                                           **_options(args))
                    _annotate_path(args.annotate, image, many).write_bytes(jpeg)
                else:
                    body = client.estimate(image, camera=args.camera, **_options(args))
            except (MoheAPIError, OSError) as exc:
                print(f"mohe: {image}: {exc}", file=sys.stderr)
                code = 1
                continue
            print(json.dumps(body)) if args.json else _print_table(image, body)
    return code


def _local(args: argparse.Namespace) -> int:
    from app.api.app import load_detector
    from app.api.routes.estimate import split_classes
    from app.api.state import detector_spec, load_cameras
    from app.core.config import Settings
    from app.core.errors import MoheError
    from app.pipeline.annotate import draw_result, encode_jpeg
    from app.pipeline.estimate import EstimateOptions, estimate_bytes
    from app.pipeline.report import result_to_dict

    settings = Settings()
    folder = args.calibrations or settings.calibrations
    cameras = load_cameras(folder, strict=False)
    wanted = args.camera or settings.default_camera or (
        next(iter(cameras)) if len(cameras) == 1 else None
    )
    if wanted is None or wanted not in cameras:
        print(f"mohe: choose --camera from {', '.join(sorted(cameras)) or '(none)'} "
              f"(profiles in {folder})", file=sys.stderr)
        return 2
    entry = cameras[wanted]
    if entry.profile is None:
        print(f"mohe: camera {wanted!r} failed to load: {entry.error}", file=sys.stderr)
        return 2
    profile = entry.profile
    spec = detector_spec(profile, settings.model)
    if args.model is not None:
        spec = spec._replace(model=args.model)
    try:
        detector = load_detector(spec, settings)
    except (FileNotFoundError, ValueError) as exc:
        print(f"mohe: {exc}", file=sys.stderr)
        return 2
    try:
        options = EstimateOptions(
            conf=args.conf, classes=split_classes([args.classes] if args.classes else None),
            method=args.method, input_mode=args.input_mode,
        )
    except MoheError as exc:
        print(f"mohe: {exc.detail}", file=sys.stderr)
        return 2
    many = len(args.images) > 1
    code = 0
    for image in args.images:
        try:
            bgr, result = estimate_bytes(image.read_bytes(), profile, detector, options,
                                         max_pixels=settings.max_pixels)
        except (MoheError, OSError) as exc:
            print(f"mohe: {image}: {getattr(exc, 'detail', exc)}", file=sys.stderr)
            code = 1
            continue
        body = result_to_dict(result, model=spec.model.stem)
        if args.annotate is not None:
            out = _annotate_path(args.annotate, image, many)
            out.write_bytes(encode_jpeg(draw_result(bgr, result, profile.geometry().roi)))
        print(json.dumps(body)) if args.json else _print_table(image, body)
    return code


def run(args: argparse.Namespace) -> int:
    return _remote(args) if args.url else _local(args)

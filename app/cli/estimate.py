"""`mohe estimate IMAGE…`: heights of the objects in images, in process or via a server."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from app.core.choices import INPUT_MODES, METHODS, PEOPLE


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("estimate", help="measure the objects in images or videos (no server "
                       "needed)")
    p.add_argument("images", nargs="*", help="JPEG/PNG/WebP/BMP files, video files, or "
                   "rtsp:// / http(s):// stream URLs (measured with track ids)")
    p.add_argument("--points", type=Path, metavar="CSV",
                   help="measure clicked head_u,head_v,foot_u,foot_v rows instead (no detector)")
    p.add_argument("--camera", help="camera id (profile file stem) or a profile file path; "
                   "default: the only camera or MOHE_DEFAULT_CAMERA")
    p.add_argument("--calibrations", type=Path, help="profiles folder (MOHE_CALIBRATIONS)")
    p.add_argument("--model", help="ONNX model path or provisioned name, e.g. centernet "
                   "(MOHE_MODEL)")
    p.add_argument("--conf", type=float, help="confidence threshold c0")
    p.add_argument("--classes", help="comma-separated COCO class names")
    p.add_argument("--method", choices=METHODS, help="height method (default auto)")
    p.add_argument("--input-mode", choices=INPUT_MODES, help="detector input mode")
    p.add_argument("--people", choices=PEOPLE, help="people's foot and head from their box "
                   "(default) or from MoveNet's ankles and face (keypoints; needs `mohe models "
                   "fetch`)")
    p.add_argument("--annotate", type=Path, metavar="OUT",
                   help="write the annotated JPEG (a folder when several images are given)")
    p.add_argument("--json", action="store_true",
                   help="one /estimate response object per image, one per line")
    p.add_argument("--fps", type=float, help="video: most frames measured per second")
    p.add_argument("--max-frames", type=int, help="video: stop after this many measured frames")
    p.add_argument("--tracks-csv", type=Path, metavar="OUT.csv",
                   help="video: one row per track (id, label, frames, first/last time, "
                   "settled height and its σ)")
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
        source = f"  from {obj['measured_from']}" if "measured_from" in obj else ""
        print(f"  {obj['label']:<14} conf {obj['confidence']:.2f}  height {height}{sigma}  "
              f"distance {dist}{why}{source}")


def _options(args: argparse.Namespace) -> dict[str, Any]:
    """The per-frame options given on the command line (absent ones left out)."""
    given = {"conf": args.conf, "classes": args.classes, "method": args.method,
             "input_mode": args.input_mode, "people": args.people}
    return {k: v for k, v in given.items() if v is not None}


def _remote(args: argparse.Namespace) -> int:
    from app.client import MoheAPIError, MoheClient
    from app.core.config import Settings

    key = args.api_key or Settings().api_key
    many = len(args.images) > 1
    code = 0
    with MoheClient(args.url, api_key=key) as client:
        for image in map(Path, args.images):
            try:
                if args.annotate is not None:
                    jpeg, result = client.estimate_annotated(image, camera=args.camera,
                                                             **_options(args))
                    _annotate_path(args.annotate, image, many).write_bytes(jpeg)
                else:
                    result = client.estimate(image, camera=args.camera, **_options(args))
                body = result.model_dump(mode="json", exclude_unset=True)  # as sent
            except (MoheAPIError, OSError) as exc:
                print(f"mohe: {image}: {exc}", file=sys.stderr)
                code = 1
                continue
            print(json.dumps(body)) if args.json else _print_table(image, body)
    return code


@contextmanager
def _held_logs(held: list[logging.LogRecord]) -> Iterator[None]:
    """The service's log records while it loads the folder, held in ``held``, not shown."""
    logger = logging.getLogger("mohe")

    def hold(record: logging.LogRecord) -> bool:
        held.append(record)
        return False

    logger.addFilter(hold)
    try:
        yield
    finally:
        logger.removeFilter(hold)


def _replay(held: list[logging.LogRecord], broken: dict[str, str]) -> None:
    """Show the held records except the per-camera profile errors: the camera in use
    reports its own (one line, exit 2), the folder's other cameras are not this run's."""
    about = tuple(f"camera {camera}: " for camera in broken)
    for record in held:
        if not (about and record.getMessage().startswith(about)):
            logging.getLogger(record.name).handle(record)
    held.clear()


def _local(args: argparse.Namespace) -> int:
    from app.cli.video import VideoJob, is_video, measure_video
    from app.core.config import Settings
    from app.core.errors import MoheError
    from app.core.paths import resolve_model
    from app.pipeline.options import EstimateOptions
    from app.pipeline.service import MeasureService

    model = None if args.model is None else resolve_model(args.model, Settings().home / "models")
    overrides: dict[str, Any] = {
        k: v for k, v in (("calibrations", args.calibrations), ("model", model)) if v is not None
    }
    settings = Settings(**overrides)
    service = MeasureService(settings)
    broken: dict[str, str] = {}
    held: list[logging.LogRecord] = []
    try:
        request = EstimateOptions.parse(_options(args))
        # Other profiles of the folder may be broken: their errors are not this run's.
        with _held_logs(held):
            broken = service.load().errors
        entry = service.resolve(args.camera)  # the camera in use: its own error, if any
        # Settled once for every image and frame; an option this camera cannot serve is
        # one line, exit 2.
        options = service.check(entry, request)
    except (MoheError, FileNotFoundError, ValueError) as exc:
        print(f"mohe: {getattr(exc, 'detail', exc)}", file=sys.stderr)
        return 2
    finally:
        _replay(held, broken)
    many = len(args.images) > 1
    code = 0
    for target in args.images:
        if is_video(target):
            job = VideoJob(service=service, entry=entry, options=options, fps=args.fps,
                           max_frames=args.max_frames, as_json=args.json,
                           tracks_csv=args.tracks_csv)
            code = max(code, measure_video(target, job))
            continue
        image = Path(target)
        try:
            measured = service.run(image.read_bytes(), entry, options, annotate=args.annotate
                                   is not None)
        except (MoheError, OSError) as exc:
            print(f"mohe: {image}: {getattr(exc, 'detail', exc)}", file=sys.stderr)
            code = 1
            continue
        if measured.jpeg is not None:
            _annotate_path(args.annotate, image, many).write_bytes(measured.jpeg)
        print(json.dumps(measured.body)) if args.json else _print_table(image, measured.body)
    service.close()
    return code


def run(args: argparse.Namespace) -> int:
    if args.points is not None:
        from app.cli.estimate_points import run_points

        return run_points(args)
    if not args.images:
        print("mohe: give one or more images (or --points CSV)", file=sys.stderr)
        return 2
    if args.url:
        from app.cli.video import is_video

        videos = [t for t in args.images if is_video(t)]
        if videos:
            print(f"mohe: {videos[0]}: videos and streams are measured in process; "
                  "drop --url", file=sys.stderr)
            return 2
        return _remote(args)
    return _local(args)

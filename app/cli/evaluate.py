"""``mohe eval``: height accuracy on KITTI-format data (object split and tracking sequences).

    mohe eval kitti DIR [--boxes gt|detector] [--ground plane|flat] [--mount-height 1.65]
                        [--classes Car Pedestrian ...] [--mode fixed|native|tiles]
                        [--method mohe|vertical|auto] [--out report.csv] [--plot report.png]
    mohe eval kitti-tracking DIR --seq 0001 [--boxes gt|detector]
                        [--ground mean-plane|flat|labels] [--planes DIR]
                        [--track-height weighted|median] [--history 300] ...
    mohe eval people [--samples DIR] [--model NAME]
    mohe eval scene [--samples DIR] [--model NAME] [--mode guided|tiles|...]

Both run the pipeline ``/estimate`` runs and print the per-class table over clean objects
(truncated 0, occluded ≤ 1); the tracking one prints it per frame and per track.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from app.core.choices import INPUT_MODES, PEOPLE
from app.tracking.defaults import DEFAULT_HISTORY, DEFAULT_PITCH_SIGMA_DEG, TRACK_ESTIMATORS

if TYPE_CHECKING:
    from collections.abc import Sequence

    import numpy as np
    import numpy.typing as npt

    from app.evaluation.runner import FrameScore, KittiFrame
    from app.pipeline.service import MeasureService

# The paper's formula is the default: the accuracy targets are stated for it.
DEFAULT_METHOD = "mohe"
TRACKING_GROUNDS = ("flat", "mean-plane", "labels")


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``mohe eval kitti``, ``mohe eval kitti-tracking`` and ``mohe eval people``."""
    parser = subparsers.add_parser(
        "eval", help="measure height accuracy on labelled data (KITTI format)",
        description="Height accuracy on KITTI-format data, through the /estimate pipeline.",
    )
    kinds = parser.add_subparsers(dest="dataset", required=True, metavar="DATASET")

    obj = kinds.add_parser("kitti", help="KITTI object layout (image_2, calib, label_2, planes)")
    obj.add_argument("dir", type=Path, help="folder with image_2/, calib/, label_2/[, planes/]")
    obj.add_argument("--ground", choices=("plane", "flat"), default="plane",
                     help="per-frame road plane from planes/ (default) or a level mount")
    _common(obj)
    obj.set_defaults(func=_run_object)

    trk = kinds.add_parser("kitti-tracking", help="one KITTI tracking sequence, with tracks")
    trk.add_argument("dir", type=Path, help="folder with image_02/, calib/, label_02/")
    trk.add_argument("--seq", required=True, help="sequence number, e.g. 0001")
    trk.add_argument(
        "--ground", choices=TRACKING_GROUNDS, default="mean-plane",
        help="mean-plane (default): the average of the plane files in --planes, the rig's "
             "mount calibrated on other drives; flat: the nominal level mount; labels: a plane "
             "fitted to this sequence's labels, a geometry-only upper bound (--boxes gt only)",
    )
    trk.add_argument("--planes", type=Path, default=None,
                     help="plane files for --ground mean-plane (default: DIR/../object/planes)")
    trk.add_argument("--track-height", choices=TRACK_ESTIMATORS, default="weighted",
                     help="per-track height: weighted (σ-weighted Huber, default) or median")
    trk.add_argument("--history", type=int, default=DEFAULT_HISTORY,
                     help=f"most recent heights a track keeps (default {DEFAULT_HISTORY})")
    trk.add_argument("--pitch-sigma", type=float, default=DEFAULT_PITCH_SIGMA_DEG,
                     metavar="DEG", help="ground pitch uncertainty for the weights "
                                         f"(default {DEFAULT_PITCH_SIGMA_DEG}°)")
    _common(trk)
    trk.set_defaults(func=_run_tracking)

    ppl = kinds.add_parser(
        "people", help="people in stride: box vs keypoints head and foot, against hand labels",
        description="Pixel height of hand-labelled people in OpenCV's sample data (vtest.avi, "
                    "messi5.jpg; fetched from Debian's opencv-doc package when missing), from "
                    "the detector's box and from MoveNet keypoints.",
    )
    ppl.add_argument("--samples", type=Path, default=None,
                     help="folder with vtest.avi and messi5.jpg (default: find or fetch them)")
    ppl.add_argument("--model", default=None,
                     help="detector ONNX path or provisioned name (default: the served model)")
    ppl.set_defaults(func=_run_people)

    scn = kinds.add_parser(
        "scene", help="small objects on the ground: real photos placed at known distances",
        description="Balls, cups, chairs and bottles (real photographs from OpenCV's, "
                    "scikit-image's and GCompris's data) standing on a rendered ground 5-15 m "
                    "ahead beside a walker, on a car-park camera and through mohe-paper-01's "
                    "own K, D and H; a table per class: recall, MAE cm, false objects, held "
                    "objects measured.",
    )
    scn.add_argument("--samples", type=Path, default=None,
                     help="folder with OpenCV's messi5.jpg and gsoc_forg_matches.jpg "
                          "(default: find or fetch opencv-doc)")
    scn.add_argument("--photos", type=Path, default=None,
                     help="folder with GCompris's chair.webp (default: find or fetch "
                          "gcompris-qt-data)")
    scn.add_argument("--model", default=None,
                     help="detector ONNX path or provisioned name (default: the served model)")
    scn.add_argument("--mode", choices=INPUT_MODES, default="guided",
                     help="detector input mode (default guided, as the service)")
    scn.set_defaults(func=_run_scene)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--boxes", choices=("gt", "detector"), default="detector",
                   help="labelled 2D boxes (geometry alone) or the detector's (default)")
    p.add_argument("--mount-height", type=float, default=1.65, metavar="M",
                   help="camera height above a level road for --ground flat (default 1.65)")
    p.add_argument("--classes", nargs="+", default=None, metavar="TYPE",
                   help="KITTI types to score (default: Car Van Truck Pedestrian "
                        "Person_sitting Cyclist)")
    p.add_argument("--mode", choices=INPUT_MODES, default="guided",
                   help="detector input mode (default guided, as the service)")
    p.add_argument("--method", choices=("mohe", "vertical", "auto"), default=DEFAULT_METHOD,
                   help="height method (default mohe, the paper's formula)")
    p.add_argument("--model", default=None,
                   help="ONNX model path or provisioned name, e.g. centernet (default: the "
                        "embedded NanoDet-m)")
    p.add_argument("--people", choices=PEOPLE, default="box",
                   help="people's foot and head from their box (default) or from MoveNet "
                        "keypoints (models/movenet-lightning)")
    p.add_argument("--conf", type=float, default=None, help="detector confidence c0 (0.25)")
    p.add_argument("--frames", type=int, default=None, metavar="N",
                   help="only the first N frames")
    p.add_argument("--out", type=Path, default=None, help="CSV, one row per labelled object")
    p.add_argument("--false-objects", type=Path, default=None, metavar="DIR",
                   help="write each frame with its false measured objects drawn (red) over "
                        "the labelled boxes (green) to DIR/<frame>.jpg (--boxes detector)")
    p.add_argument("--plot", type=Path, default=None,
                   help="PNG: estimated vs true height, error vs distance")
    p.add_argument("--ground-sigma", type=_non_negative, default=0.0, metavar="M",
                   help="the road's σ off each frame's plane 10 m ahead, in every height's σ "
                        "and the plausibility check (default 0)")


def _non_negative(text: str) -> float:
    import math

    value = float(text)
    if not (math.isfinite(value) and value >= 0.0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


def _run_object(args: argparse.Namespace) -> int:
    from app.evaluation.kitti import flat_plane
    from app.evaluation.runner import object_frames

    frames = object_frames(args.dir)[: args.frames]
    if args.ground == "plane":
        missing = [f.index for f in frames if f.plane_cam0 is None]
        if missing:
            print(f"error: --ground plane but no planes/ file for frames {missing[:5]}; "
                  "use --ground flat")
            return 2
        planes = [f.plane_cam0 for f in frames if f.plane_cam0 is not None]
    else:
        planes = [flat_plane(args.mount_height)] * len(frames)
    title = (f"KITTI object {args.dir} · {len(frames)} frames · boxes {args.boxes}"
             f"{'' if args.boxes == 'gt' else ' (' + args.mode + ')'} · ground {args.ground}"
             f" · method {args.method}")
    return _evaluate(args, frames, planes, title, tracking=False)


def _run_people(args: argparse.Namespace) -> int:
    from app.core.config import Settings
    from app.core.paths import resolve_model
    from app.detection.detector import Detector
    from app.detection.pose import PoseEstimator
    from app.evaluation import opencv_samples
    from app.evaluation.people_pixels import evaluate_people, summary
    from app.pipeline.detector_sessions import pose_model_path

    settings = Settings()
    try:
        samples = args.samples or opencv_samples.fetch(settings.home)
    except (RuntimeError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    model = resolve_model(args.model, settings.home / "models") if args.model else settings.model
    pose_path = pose_model_path(settings)
    for path in (model, pose_path):
        if not Path(path).is_file():
            print(f"error: no model at {path}: run `mohe models fetch`", file=sys.stderr)
            return 2
    detector = Detector.from_path(model, intra_op_threads=settings.threads)
    pose = PoseEstimator.from_path(pose_path, intra_op_threads=settings.threads)
    results = evaluate_people(Path(samples), detector, pose)
    print(f"people in stride · {samples} · detector {Path(model).name} (tiles) · pose "
          f"{pose_path.name}")
    print(f"{'image':<15} {'pose':<18} {'label px':>8} {'box px':>7} {'box %':>6} "
          f"{'kp px':>6} {'kp %':>6}  kp used")
    for r in results:
        box, kp = r.error_pct("box"), r.error_pct("keypoints")
        print(f"{r.image:<15} {r.label.pose:<18} {r.label.height_px:8.1f} "
              f"{_num(r.box_height_px, 7)} {_num(box, 6, '+')} "
              f"{_num(r.keypoints_height_px, 6)} {_num(kp, 6, '+')}  "
              f"{'yes' if r.keypoints_used else 'no (box)'}")
    for method, s in summary(results).items():
        print(f"{method:<9}: {int(s['found'])}/{int(s['labelled'])} found, pixel-height MAE "
              f"{s['mae_pct']:.1f} %, bias {s['bias_pct']:+.1f} %, worst {s['max_abs_pct']:.1f} %")
    return 0


def _run_scene(args: argparse.Namespace) -> int:
    import time

    from app.core.config import Settings
    from app.core.paths import resolve_model
    from app.detection.detector import Detector
    from app.evaluation import gcompris_photos, opencv_samples
    from app.evaluation.small_objects import (
        SCENE_CLASSES,
        ClassScore,
        format_scores,
        merge_scores,
        render_scenes,
        score_frame,
    )
    from app.pipeline.estimate import estimate_frame
    from app.pipeline.options import EstimateOptions

    settings = Settings()
    try:
        samples = args.samples or opencv_samples.fetch(settings.home)
        photos = args.photos or gcompris_photos.fetch(settings.home)
    except (RuntimeError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    model = resolve_model(args.model, settings.home / "models") if args.model else settings.model
    if not Path(model).is_file():
        print(f"error: no model at {model}: run `mohe models fetch`", file=sys.stderr)
        return 2
    detector = Detector.from_path(model, intra_op_threads=settings.threads)
    options = EstimateOptions(classes=list(SCENE_CLASSES), input_mode=args.mode)
    by_camera: dict[str, list[dict[str, ClassScore]]] = {}
    ms: list[float] = []
    scenes = render_scenes(Path(samples), Path(__file__).parents[2], Path(photos))
    for profile, frame, truths in scenes:
        start = time.perf_counter()
        result = estimate_frame(frame, profile, detector, options)
        ms.append((time.perf_counter() - start) * 1000.0)
        by_camera.setdefault(profile.id, []).append(score_frame(
            truths, result.detections.labels, result.detections.xyxy.astype(float),
            result.heights.height_m))
    print(f"small objects on the ground · detector {Path(model).name} ({args.mode}) · "
          f"classes {', '.join(SCENE_CLASSES)}")
    for camera, parts in by_camera.items():
        print(format_scores(merge_scores(parts), f"camera {camera} · {len(parts)} frames"))
    print(f"pipeline time per frame: mean {sum(ms) / len(ms):.1f} ms")
    return 0


def _num(value: float | None, width: int, sign: str = "") -> str:
    """``value`` with one decimal in ``width`` characters (``sign="+"``: always signed)."""
    return f"{'-':>{width}}" if value is None else f"{value:{sign}{width}.1f}"


def _run_tracking(args: argparse.Namespace) -> int:
    from app.evaluation.kitti import (
        fit_label_plane,
        flat_plane,
        mean_plane,
        read_plane,
        read_tracking_labels,
    )
    from app.evaluation.runner import tracking_frames

    frames = tracking_frames(args.dir, args.seq)[: args.frames]
    if args.ground == "labels":
        if args.boxes != "gt":
            print("error: --ground labels fits the road to the labels, which a user does not "
                  "have; it is allowed only with --boxes gt (a geometry-only upper bound)")
            return 2
        labels = read_tracking_labels(args.dir / "label_02" / f"{args.seq}.txt").objects()
        plane = fit_label_plane(labels)
    elif args.ground == "mean-plane":
        folder = args.planes or args.dir.parent / "object" / "planes"
        files = sorted(Path(folder).glob("*.txt"))
        if not files:
            print(f"error: no plane files in {folder}; pass --planes DIR or --ground flat")
            return 2
        plane = mean_plane([read_plane(f) for f in files])
    else:
        plane = flat_plane(args.mount_height)
    title = (f"KITTI tracking {args.seq} · {len(frames)} frames · boxes {args.boxes}"
             f"{'' if args.boxes == 'gt' else ' (' + args.mode + ')'} · ground {args.ground}"
             f" [{', '.join(f'{v:+.4f}' for v in plane)}] · method {args.method}")
    return _evaluate(args, frames, [plane] * len(frames), title, tracking=True)


def _evaluate(
    args: argparse.Namespace,
    frames: list[KittiFrame],
    planes: list[npt.NDArray[np.float64]],
    title: str,
    *,
    tracking: bool,
) -> int:
    import numpy as np

    from app.evaluation.matching import KITTI_FAMILY
    from app.evaluation.report import (
        ObjectScores,
        class_statistics,
        false_measured_summary,
        format_table,
        id_switches,
        whole_track_heights,
        write_csv,
    )
    from app.evaluation.runner import every_class_options, score_frames
    from app.pipeline.options import EstimateOptions
    from app.pipeline.track import FrameTracker

    if args.classes is not None:
        unknown = [c for c in args.classes if c not in KITTI_FAMILY]
        if unknown:
            print(f"error: unknown KITTI type {', '.join(unknown)}; "
                  f"choose from {' '.join(KITTI_FAMILY)}")
            return 2
    options = EstimateOptions(method=args.method, conf=args.conf, input_mode=args.mode)
    service = _service(args.model) if args.boxes == "detector" else _service(None)
    if args.boxes == "detector":
        # Keypoints re-measure detected people only: labelled boxes are the box's own edges.
        options = every_class_options(options).model_copy(update={"people": args.people})
    tracker = None
    if tracking:
        # The camera's height above the (single) plane used for every frame of the sequence.
        a, b, c, d = planes[0]
        tracker = FrameTracker(
            history=args.history, estimator=args.track_height,
            pitch_sigma_deg=args.pitch_sigma, camera_height_m=abs(d) / np.hypot(np.hypot(a, b), c),
        )
    results = list(score_frames(frames, planes, options, service=service,
                                use_detector=args.boxes == "detector", tracker=tracker,
                                input_mode=args.mode, ground_sigma_m=args.ground_sigma))
    scores = ObjectScores.concat([r.scores for r in results])
    ms = np.array([r.pipeline_ms for r in results])
    print(title)
    print(format_table(class_statistics(scores, types=args.classes), title="per frame"))
    if tracking:
        print(format_table(class_statistics(scores, track=True, types=args.classes),
                           title=f"per track, causal ({_estimator_words(args)}, as /stream "
                                 "returns)"))
        print(format_table(class_statistics(whole_track_heights(scores), track=True,
                                            types=args.classes),
                           title="per track, whole track (the track's height at its last "
                                 "frame)"))
        print(f"identity switches: {id_switches(scores)} over all labelled boxes, "
              f"{id_switches(scores, clean_only=True)} over clean ones (a labelled track's "
              "matched tracker id changes)")
    if args.boxes == "detector":
        print(false_measured_summary([r.false_labels for r in results]))
        if args.false_objects is not None:
            _write_false_objects(args.false_objects, frames, results)
    if ms.size:
        print(f"pipeline time per frame: mean {ms.mean():.1f} ms, median {np.median(ms):.1f} ms")
    if args.out is not None:
        write_csv(scores, args.out, tracking=tracking)
        print(f"wrote {args.out} ({len(scores)} objects)")
    if args.plot is not None:
        from app.evaluation.plot import save_report_plot

        save_report_plot(scores, args.plot, title=title.split(" · ", 1)[-1])
        print(f"wrote {args.plot}")
    return 0


def _write_false_objects(folder: Path, frames: Sequence[KittiFrame],
                         results: Sequence[FrameScore]) -> None:
    """DIR/<frame index>.jpg per frame: its false measured objects over the labelled boxes."""
    import cv2
    import numpy as np

    from app.evaluation.report import draw_false_objects

    folder.mkdir(parents=True, exist_ok=True)
    for frame, result in zip(frames, results, strict=True):
        image = cv2.imread(str(frame.image_path), cv2.IMREAD_COLOR)
        if image is None:
            continue
        drawn = draw_false_objects(np.asarray(image, np.uint8), frame.labelled_xyxy,
                                   result.false_xyxy,
                                   result.false_labels, result.false_height_m)
        cv2.imwrite(str(folder / f"{frame.index:06d}.jpg"), drawn)
    print(f"wrote {len(results)} frames with their false measured objects to {folder}")


def _estimator_words(args: argparse.Namespace) -> str:
    if args.track_height == "median":
        return f"median of the last {args.history} heights"
    return (f"σ-weighted Huber over the last {args.history} heights, "
            f"σθ {args.pitch_sigma}°")


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _service(model: str | None) -> MeasureService:
    """The measuring service on the given model (a path or a provisioned name such as
    ``centernet``), or on the model the service serves by default (provisioned here when
    missing), with MOHE_PROVIDERS / MOHE_THREADS as the server would use them."""
    from app.core.config import Settings
    from app.core.paths import resolve_model
    from app.models.quantize import ensure_served_model
    from app.pipeline.service import MeasureService

    settings = Settings()
    if model is not None:
        return MeasureService(Settings(model=resolve_model(model, settings.home / "models")))
    return MeasureService(Settings(model=ensure_served_model(settings.home, log=_stderr)))

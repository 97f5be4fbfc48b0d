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
import re
from pathlib import Path

from app.cli.calibrate.survey import _import, _intrinsics, _markers, _mount, _plane, _roi
from app.cli.calibrate.walk import register_walk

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

    register_walk(sub, common)
    for child in sub.choices.values():
        _accept_negative_numbers(child)



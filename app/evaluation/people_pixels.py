"""People in stride: how far the head and foot points of the box and of the keypoints lie
from hand-marked ones, on real photographs and surveillance frames of walking people.

No calibration comes with these images, so the comparison is in pixels: each labelled
person has the row of the top of the head (the vertex, hair included) and of the lowest
sole, marked by hand on a 4-5x magnified crop (``LABELS``; about ±1 px). Each method's
person height in pixels, foot row minus head row, is compared with the labelled one. For a
camera measuring that person the height error in per cent is, to first order, the same
(HE-Net scales the pixel span at the foot's depth), so this measures the height of people
in stride without needing the camera.

The images are OpenCV's sample data (``opencv_samples``): ``vtest.avi``, a fixed
surveillance camera over a campus crossing with people walking in every direction (frames
300 and 700), and ``messi5.jpg``, a footballer lunging to kick (stride, arms out). Boxes
come from the detector (``tiles`` mode: there is no camera for ``guided``), keypoints from
MoveNet on those boxes, foot and head from `app.pipeline.keypoints.foot_head_from_keypoints`
as the service computes them for people=keypoints.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from app.detection.detector import Detector
from app.detection.pose import PoseEstimator
from app.pipeline.keypoints import foot_head_from_keypoints


@dataclass(frozen=True)
class PersonLabel:
    """One person marked by hand: a column on the body, the head-top row and the lowest
    sole row, frame px; ``pose`` says what the person is doing."""

    x_px: float
    head_y_px: float
    sole_y_px: float
    pose: str

    @property
    def height_px(self) -> float:
        return self.sole_y_px - self.head_y_px


#: image -> people. ``vtest.avi#N`` is frame N of the video.
LABELS: dict[str, tuple[PersonLabel, ...]] = {
    "vtest.avi#300": (
        PersonLabel(202, 160.0, 234.0, "walking, front"),
        PersonLabel(329, 211.0, 295.5, "walking, back"),
        PersonLabel(310, 159.5, 230.0, "walking, back"),
        PersonLabel(596, 160.0, 233.5, "walking, front"),
        PersonLabel(631, 160.0, 233.5, "walking, front"),
        PersonLabel(254, 159.0, 221.5, "walking, side"),
    ),
    "vtest.avi#700": (
        PersonLabel(381, 172.5, 254.5, "walking, front"),
        PersonLabel(486, 136.5, 199.5, "standing, back"),
        PersonLabel(293, 213.5, 293.0, "walking, back"),
        PersonLabel(198, 166.5, 238.0, "walking, side"),
        PersonLabel(533, 166.5, 234.0, "walking, back"),
        PersonLabel(707, 218.5, 306.5, "long stride, side"),
        PersonLabel(123, 287.0, 394.5, "walking, back"),
    ),
    "messi5.jpg": (PersonLabel(250, 62.0, 334.5, "lunge, arms out"),),
}


@dataclass(frozen=True)
class PersonResult:
    """One labelled person and what each method made of it (px; None: not detected)."""

    image: str
    label: PersonLabel
    box_xyxy: tuple[float, float, float, float] | None
    box_height_px: float | None
    keypoints_height_px: float | None
    keypoints_used: bool

    def error_pct(self, method: str) -> float | None:
        """Signed error of a method's pixel height, per cent of the labelled one."""
        got = self.box_height_px if method == "box" else self.keypoints_height_px
        return None if got is None else 100.0 * (got - self.label.height_px) / self.label.height_px


def load_image(samples: Path, name: str) -> npt.NDArray[np.uint8]:
    """An image of ``LABELS`` from the samples folder, BGR (H, W, 3) uint8."""
    file, _, frame = name.partition("#")
    path = samples / file
    if not frame:
        image = cv2.imread(str(path))
    else:
        capture = cv2.VideoCapture(str(path))
        capture.set(cv2.CAP_PROP_POS_FRAMES, int(frame))
        ok, image = capture.read()
        capture.release()
        image = image if ok else None
    if image is None:
        raise FileNotFoundError(f"cannot read {name} from {samples}")
    return np.ascontiguousarray(image, dtype=np.uint8)


def match_person(boxes: npt.NDArray[np.float64], label: PersonLabel) -> int | None:
    """The index of the person box (N, 4) px that holds the label's column and overlaps
    its head-to-sole span most (at least half of it), else None."""
    if not len(boxes):
        return None
    inside = (boxes[:, 0] <= label.x_px) & (label.x_px <= boxes[:, 2])
    overlap = np.minimum(boxes[:, 3], label.sole_y_px) - np.maximum(boxes[:, 1], label.head_y_px)
    union = np.maximum(boxes[:, 3], label.sole_y_px) - np.minimum(boxes[:, 1], label.head_y_px)
    score = np.where(inside, overlap / union, -1.0)
    best = int(np.argmax(score))
    return best if score[best] >= 0.5 else None


def evaluate_people(
    samples: Path,
    detector: Detector,
    pose: PoseEstimator,
    labels: dict[str, Sequence[PersonLabel]] | None = None,
) -> list[PersonResult]:
    """Every labelled person: the detector's person boxes (tiles mode), MoveNet on them, and
    each method's pixel height."""
    results = []
    for name, people in (labels or LABELS).items():
        image = load_image(samples, name)
        found = detector.detect(image, input_mode="tiles").detections
        rows = [i for i, label in enumerate(found.labels) if label == "person"]
        boxes = np.asarray(found.xyxy, np.float64)[rows].reshape(-1, 4)
        for label in people:
            k = match_person(boxes, label)
            if k is None:
                results.append(PersonResult(name, label, None, None, None, False))
                continue
            box = boxes[k : k + 1]
            keypoints = pose.keypoints(image, box)
            foot, head, used = foot_head_from_keypoints(box, keypoints)
            results.append(PersonResult(
                name, label, (box[0, 0], box[0, 1], box[0, 2], box[0, 3]),
                float(box[0, 3] - box[0, 1]), float(foot[0, 1] - head[0, 1]), bool(used[0]),
            ))
    return results


def summary(results: Sequence[PersonResult]) -> dict[str, dict[str, float]]:
    """Per method: people found, mean absolute and signed error, per cent of the label."""
    out: dict[str, dict[str, float]] = {}
    for method in ("box", "keypoints"):
        errors = [e for r in results if (e := r.error_pct(method)) is not None]
        out[method] = {
            "found": float(len(errors)),
            "labelled": float(len(results)),
            "mae_pct": float(np.mean(np.abs(errors))) if errors else float("nan"),
            "bias_pct": float(np.mean(errors)) if errors else float("nan"),
            "max_abs_pct": float(np.max(np.abs(errors))) if errors else float("nan"),
        }
    return out

"""People from keypoints: foot from the lowest ankle, head top from the face and the box top."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from support import KITTI

from app.pipeline.keypoints import ANKLE_TO_SOLE, EYE_TO_VERTEX, foot_head_from_keypoints

PACKAGE_POSE = "models/movenet-lightning/movenet-lightning.onnx"


def _person(box_top: float, score: float = 0.9) -> tuple[np.ndarray, np.ndarray]:
    """A standing person: eyes and ears at y 110, ankles at 400 and 396, box bottom 406."""
    kp = np.zeros((1, 17, 3))
    kp[0, :, 2] = 0.05
    kp[0, 1:5] = [[98, 110, score], [102, 110, score], [95, 110, score], [105, 110, score]]
    kp[0, 15:17] = [[90, 400, score], [110, 396, score]]
    return np.array([[70.0, box_top, 130.0, 406.0]]), kp


def test_raised_arms_do_not_make_people_taller() -> None:
    box, kp = _person(box_top=20.0)  # hands far above the head
    foot, head, used = foot_head_from_keypoints(box, kp)
    span = 400.0 - 110.0
    assert used.tolist() == [True]
    assert head[0, 1] == pytest.approx(110.0 - EYE_TO_VERTEX * span)
    assert foot[0].tolist() == pytest.approx([90.0, 400.0 + ANKLE_TO_SOLE * span])


def test_the_box_top_is_kept_when_it_is_the_head() -> None:
    box, kp = _person(box_top=92.0)
    _, head, _ = foot_head_from_keypoints(box, kp)
    assert head[0, 1] == 92.0


@pytest.mark.parametrize("n", [0, 1])
def test_unsure_keypoints_fall_back_to_the_box(n: int) -> None:
    box, kp = _person(box_top=20.0, score=0.1)
    foot, head, used = foot_head_from_keypoints(box[:n], kp[:n])
    assert used.tolist() == [False] * n
    assert foot.tolist() == [[100.0, 406.0]] * n and head.tolist() == [[100.0, 20.0]] * n


@pytest.mark.kitti
@pytest.mark.skipif(not (KITTI / "object" / "image_2" / "000000.png").is_file(),
                    reason=f"no KITTI data at {KITTI}")
def test_movenet_finds_a_walker_in_stride() -> None:
    from pathlib import Path

    from app.detection.pose import PoseEstimator

    model = Path(__file__).resolve().parents[2] / PACKAGE_POSE
    if not model.is_file():
        pytest.skip(f"no pose model at {model} (mohe models fetch)")
    pose = PoseEstimator.from_path(model)
    image = cv2.imread(str(KITTI / "object" / "image_2" / "000000.png"))
    box = np.array([[714.0, 152.0, 805.0, 306.0]])  # NanoDet's box of the labelled pedestrian
    kp = pose.keypoints(image, box)
    foot, head, used = foot_head_from_keypoints(box, kp)
    assert used.tolist() == [True]
    # Ankles near the box bottom, the face near its top, inside the box horizontally.
    assert 290 < foot[0, 1] < 312 and 145 < head[0, 1] < 170
    assert 714 < foot[0, 0] < 805 and 714 < head[0, 0] < 805

"""MoveNet SinglePose on person boxes: 17 COCO keypoints per box, in frame pixels.

The provisioned ``movenet-lightning`` (:mod:`app.models.package_models`) takes one
(1, 192, 192, 3) int32 RGB crop and returns (1, 1, 17, 3): y, x in 0..1 of the crop and a
score, keypoints in COCO order (nose, eyes, ears, shoulders, elbows, wrists, hips, knees,
ankles; left before right). Each box is cropped as a square around its centre, ``CROP_SCALE``
times its longer side (MoveNet sees whole people with some margin), padded with black where
it leaves the frame. The session has a batch of one: one run per box, so the cost is
bounded by running it only on the boxes that need it (plausible people).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from app.core.types import F64

CROP_SCALE = 1.25
NUM_KEYPOINTS = 17


class PoseEstimator:
    """A loaded MoveNet SinglePose model; thread-safe like the ONNX Runtime session."""

    def __init__(self, session: Any, size_px: int) -> None:
        self._session = session
        self._input = session.get_inputs()[0].name
        self.size_px = size_px

    @classmethod
    def from_path(
        cls, path: str | Path, *, providers: Sequence[str] | None = None,
        intra_op_threads: int | None = None,
    ) -> PoseEstimator:
        """Load the model; raises FileNotFoundError (with how to provision) or ValueError."""
        import onnxruntime as ort

        model_path = Path(path)
        if not model_path.is_file():
            raise FileNotFoundError(
                f"no pose model at {model_path} (provisioned by `mohe models fetch`)"
            )
        options = ort.SessionOptions()
        if intra_op_threads is not None:
            options.intra_op_num_threads = intra_op_threads
        session = ort.InferenceSession(str(model_path), options,
                                       providers=list(providers or ["CPUExecutionProvider"]))
        shape = session.get_inputs()[0].shape
        if len(shape) != 4 or shape[1] != shape[2] or not isinstance(shape[1], int):
            raise ValueError(f"{model_path}: expected a (1, S, S, 3) input, got {shape}")
        return cls(session, int(shape[1]))

    def crop(self, image_bgr: npt.NDArray[np.uint8], boxes_xyxy: npt.ArrayLike) -> PoseCrops:
        """Stage 1: N boxes (N, 4) px of a BGR (H, W, 3) frame as MoveNet's inputs."""
        boxes = np.asarray(boxes_xyxy, dtype=np.float64).reshape(-1, 4)
        centre = 0.5 * (boxes[:, :2] + boxes[:, 2:])
        side = CROP_SCALE * np.maximum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1])
        side = np.maximum(side, 1.0)
        origin = centre - 0.5 * side[:, None]
        s = self.size_px
        rgb = image_bgr[:, :, ::-1]
        crops = np.zeros((boxes.shape[0], s, s, 3), np.int32)
        for i in range(boxes.shape[0]):  # one warp per box: the session takes one at a time
            scale = s / side[i]
            warp = np.array([[scale, 0.0, -origin[i, 0] * scale],
                             [0.0, scale, -origin[i, 1] * scale]])
            crops[i] = cv2.warpAffine(rgb, warp, (s, s), flags=cv2.INTER_LINEAR,
                                      borderMode=cv2.BORDER_CONSTANT)
        return PoseCrops(crops, origin, side)

    def infer(self, crops: PoseCrops) -> F64:
        """Stage 2, the session runs alone: (N, 17, 3) y, x in 0..1 of each crop, score."""
        out = np.zeros((crops.crops.shape[0], NUM_KEYPOINTS, 3))
        for i in range(crops.crops.shape[0]):
            (pred,) = self._session.run(None, {self._input: crops.crops[i : i + 1]})
            out[i] = pred[0, 0]
        return out

    def keypoints(self, image_bgr: npt.NDArray[np.uint8], boxes_xyxy: npt.ArrayLike) -> F64:
        """(N, 17, 3) x px, y px, score for N boxes (N, 4) px of a BGR (H, W, 3) frame."""
        crops = self.crop(image_bgr, boxes_xyxy)
        return crops.to_frame(self.infer(crops))


@dataclass(frozen=True)
class PoseCrops:
    """N person boxes cut out for MoveNet: ``crops`` (N, S, S, 3) int32 RGB, each the square
    of side ``side_px`` (N,) px whose top-left corner is ``origin_px`` (N, 2) px."""

    crops: npt.NDArray[np.int32]
    origin_px: F64
    side_px: F64

    def to_frame(self, yx_score: F64) -> F64:
        """MoveNet's (N, 17, 3) y, x in 0..1 of each crop, score -> x px, y px, score."""
        side = self.side_px[:, None]
        x = self.origin_px[:, None, 0] + yx_score[..., 1] * side
        y = self.origin_px[:, None, 1] + yx_score[..., 0] * side
        return np.stack([x, y, yx_score[..., 2]], axis=-1)

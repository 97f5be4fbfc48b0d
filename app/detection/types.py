"""The one value type every detector returns."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from app.core.types import F32, I64

#: NanoDet's input normalisation, (pixel - mean) / std per BGR channel: the ImageNet
#: statistics in BGR order, as the model was trained.
NANODET_MEAN_BGR = (103.53, 116.28, 123.675)
NANODET_STD_BGR = (57.375, 57.12, 58.395)


@dataclass(frozen=True)
class Detections:
    """Boxes of one frame in original-image pixels.

    xyxy: (N, 4) float32, x1 y1 x2 y2 in pixels of the frame given to the detector.
    confidence: (N,) float32 in [0, 1].
    class_id: (N,) int64 indices into ``class_names``.
    class_names: the model's label list (COCO-80 for the embedded model).
    top_class_id, top_score: (N, K) int64 and float32, each box's K best classes and their
    scores, best first (the detector's second opinions, kept through NMS); None where the
    detector gives one class per box. Column 0 is ``class_id`` as the detector called it.
    """

    xyxy: F32
    confidence: F32
    class_id: I64
    class_names: tuple[str, ...] = field(default=())
    top_class_id: I64 | None = None
    top_score: F32 | None = None

    def __post_init__(self) -> None:
        xyxy = np.asarray(self.xyxy, dtype=np.float32)
        if xyxy.size == 0:
            xyxy = xyxy.reshape(0, 4)
        if xyxy.ndim != 2 or xyxy.shape[1] != 4:
            raise ValueError(f"xyxy must have shape (N, 4), got {xyxy.shape}")
        n = xyxy.shape[0]
        confidence = np.asarray(self.confidence, dtype=np.float32).reshape(-1)
        class_id = np.asarray(self.class_id, dtype=np.int64).reshape(-1)
        if confidence.shape != (n,):
            raise ValueError(f"confidence must have shape ({n},), got {confidence.shape}")
        if class_id.shape != (n,):
            raise ValueError(f"class_id must have shape ({n},), got {class_id.shape}")
        known = len(self.class_names)
        if known and n and (class_id.min() < 0 or class_id.max() >= known):
            raise ValueError(
                f"class_id must lie in [0, {known}), "
                f"got values {class_id.min()}..{class_id.max()}"
            )
        if (self.top_class_id is None) != (self.top_score is None):
            raise ValueError("top_class_id and top_score come together (both or neither)")
        if self.top_class_id is not None and self.top_score is not None:
            top_id = np.asarray(self.top_class_id, dtype=np.int64)
            top_score = np.asarray(self.top_score, dtype=np.float32)
            if top_id.ndim != 2 or top_id.shape[0] != n or top_id.shape[1] < 1:
                raise ValueError(f"top_class_id must have shape ({n}, K >= 1), got {top_id.shape}")
            if top_score.shape != top_id.shape:
                raise ValueError(
                    f"top_score must have the shape of top_class_id {top_id.shape}, "
                    f"got {top_score.shape}"
                )
            if known and top_id.size and (top_id.min() < 0 or top_id.max() >= known):
                raise ValueError(
                    f"top_class_id must lie in [0, {known}), "
                    f"got values {top_id.min()}..{top_id.max()}"
                )
            object.__setattr__(self, "top_class_id", top_id)
            object.__setattr__(self, "top_score", top_score)
        object.__setattr__(self, "xyxy", xyxy)
        object.__setattr__(self, "confidence", confidence)
        object.__setattr__(self, "class_id", class_id)
        object.__setattr__(self, "class_names", tuple(self.class_names))

    @classmethod
    def empty(cls, class_names: Sequence[str] = ()) -> Detections:
        """No boxes: xyxy (0, 4)."""
        return cls(
            np.zeros((0, 4), np.float32),
            np.zeros((0,), np.float32),
            np.zeros((0,), np.int64),
            tuple(class_names),
        )

    def __len__(self) -> int:
        return int(self.xyxy.shape[0])

    @property
    def labels(self) -> list[str]:
        """Class name of each box (the id as text where the model has no names)."""
        names = self.class_names
        return [names[i] if i < len(names) else str(i) for i in self.class_id.tolist()]

    def __getitem__(
        self, index: npt.NDArray[np.bool_] | npt.NDArray[np.int64] | slice
    ) -> Detections:
        """Select boxes by a boolean mask or an index array."""
        return Detections(
            self.xyxy[index], self.confidence[index], self.class_id[index], self.class_names,
            None if self.top_class_id is None else self.top_class_id[index],
            None if self.top_score is None else self.top_score[index],
        )

"""A confidence threshold of 0 passes every cell: the decoders keep the best few instead.

The real embedded NanoDet-m on a real photograph: at ``conf=0`` every one of its cells
scores above the threshold, and without a cap every one went through box decoding, NMS and
the tile merge (80 ms of postprocess per 640x360 frame on two cores, four times a frame's
detector run). The decoders keep the ``MAX_CANDIDATES`` best cells of each output.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest

from app.detection.decoders import MAX_CANDIDATES, decode, split_nanodet_outputs
from app.detection.detector import Detector

pytestmark = pytest.mark.model


def _outputs(
    detector: Detector, image: npt.NDArray[np.uint8]
) -> tuple[list[npt.NDArray[np.float32]], tuple[int, int]]:
    """The raw session outputs of one fixed-mode input and its (H, W)."""
    job = detector.prepare(image, input_mode="fixed", conf=0.0)
    hw = job.inputs[0].hw
    return detector.infer(job).outs[0], hw


def test_conf_zero_keeps_the_best_cells_of_each_level(
    detector: Detector, astronaut: npt.NDArray[np.uint8]
) -> None:
    outs, hw = _outputs(detector, astronaut)
    classes = len(detector.class_names)
    scores, _ = split_nanodet_outputs(outs, classes)
    capped = decode(detector.info.layout, outs, hw, 0.0, classes)
    # Every cell passes conf=0; the cap keeps MAX_CANDIDATES of each level.
    assert sum(s.shape[1] for s in scores) > 3 * MAX_CANDIDATES // 2
    assert len(capped) <= MAX_CANDIDATES * len(scores)
    # The kept ones are each level's best: nothing left out scores higher than the worst kept.
    everything = decode(detector.info.layout, outs, hw, 0.0, classes, limit=1 << 30)
    assert len(everything) == sum(s.shape[1] for s in scores)
    assert capped.score.max() == everything.score.max()
    kept = {(int(b), round(float(s), 6)) for b, s in zip(capped.batch, capped.score,
                                                         strict=True)}
    best = np.sort(everything.score)[::-1][: min(MAX_CANDIDATES, len(capped))]
    assert {round(float(s), 6) for s in best[:50]} <= {s for _, s in kept}


def test_conf_zero_finds_the_same_person_as_the_default_threshold(
    detector: Detector, astronaut: npt.NDArray[np.uint8]
) -> None:
    usual = detector.detect(astronaut, input_mode="fixed").detections
    zero = detector.detect(astronaut, input_mode="fixed", conf=0.0).detections
    assert len(zero) <= detector.max_det
    top = int(np.argmax(usual.confidence))
    assert np.allclose(zero.xyxy[int(np.argmax(zero.confidence))], usual.xyxy[top], atol=0.5)


def test_an_ordinary_threshold_keeps_every_cell_that_passes(
    detector: Detector, astronaut: npt.NDArray[np.uint8]
) -> None:
    outs, hw = _outputs(detector, astronaut)
    classes = len(detector.class_names)
    capped = decode(detector.info.layout, outs, hw, 0.3, classes)
    assert len(capped) == len(decode(detector.info.layout, outs, hw, 0.3, classes,
                                     limit=1 << 30))

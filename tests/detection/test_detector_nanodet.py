"""The real embedded NanoDet-m on a real photograph."""

from __future__ import annotations

import threading

import numpy as np
import numpy.typing as npt
import pytest

from app.core.choices import INPUT_MODES
from app.detection.boxes import box_iou
from app.detection.detector import Detector

#: every_run: the runs themselves are under test here (from several threads at once).
pytestmark = [pytest.mark.model, pytest.mark.every_run]

ASTRONAUT_PERSON_XYXY = np.array([[14, 14, 364, 507]], np.float32)


def _best_person(det_xyxy: npt.NDArray[np.float32], labels: list[str],
                 conf: npt.NDArray[np.float32]) -> tuple[float, float]:
    """(confidence, IoU with the reference box) of the person that overlaps it most."""
    person = np.array([label == "person" for label in labels])
    assert person.any(), f"no person among {labels}"
    iou = box_iou(det_xyxy[person], ASTRONAUT_PERSON_XYXY)[:, 0]
    best = int(iou.argmax())
    return float(conf[person][best]), float(iou[best])


@pytest.mark.parametrize("mode", ["fixed", "tiles"])
def test_astronaut_is_a_person(
    detector: Detector, astronaut: npt.NDArray[np.uint8], mode: str
) -> None:
    out = detector.detect(astronaut, input_mode=mode)
    conf, iou = _best_person(out.detections.xyxy, out.detections.labels, out.detections.confidence)
    assert conf >= 0.5
    assert iou >= 0.8
    assert set(out.timings_ms) == {"preprocess", "inference", "postprocess"}


def test_native_mode_runs_at_the_frames_own_size(
    detector: Detector, astronaut: npt.NDArray[np.uint8]
) -> None:
    # The converted graph has dynamic height/width, so 512x512 goes in unscaled.
    assert detector.info.dynamic_hw and detector.info.dynamic_batch
    out = detector.detect(astronaut, input_mode="native")
    conf, iou = _best_person(out.detections.xyxy, out.detections.labels, out.detections.confidence)
    assert conf >= 0.5
    assert iou >= 0.6


def test_model_info(detector: Detector) -> None:
    assert detector.info.layout == "nanodet"
    assert detector.info.input_size == 416
    assert len(detector.class_names) == 80 and detector.class_names[0] == "person"
    assert detector.info.providers == ("CPUExecutionProvider",)
    assert len(detector.info.sha256) == 64


def test_boxes_in_original_pixels_of_a_wide_frame(
    detector: Detector, astronaut: npt.NDArray[np.uint8]
) -> None:
    # The photo pasted at x=700 into a grey 1280x720 frame: the person moves by exactly that.
    frame = np.full((720, 1280, 3), 114, np.uint8)
    frame[100:612, 700:1212] = astronaut
    for mode in INPUT_MODES:
        det = detector.detect(frame, input_mode=mode).detections
        shifted = det.xyxy - np.array([700, 100, 700, 100], np.float32)
        conf, iou = _best_person(shifted, det.labels, det.confidence)
        assert conf >= 0.5, mode
        assert iou >= 0.6, mode


def test_detect_from_several_threads(
    detector: Detector, astronaut: npt.NDArray[np.uint8]
) -> None:
    reference = detector.detect(astronaut, input_mode="fixed").detections
    results: list[npt.NDArray[np.float32]] = []

    def work() -> None:
        for _ in range(3):
            results.append(detector.detect(astronaut, input_mode="fixed").detections.xyxy)

    threads = [threading.Thread(target=work) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(results) == 9
    for xyxy in results:
        np.testing.assert_allclose(xyxy, reference.xyxy, atol=1e-3)


def test_rejects_a_non_bgr_image(detector: Detector) -> None:
    with pytest.raises(ValueError, match=r"\(H, W, 3\) uint8"):
        detector.detect(np.zeros((100, 100), np.uint8))
    with pytest.raises(ValueError, match="input_mode must be one of"):
        detector.detect(np.zeros((100, 100, 3), np.uint8), input_mode="huge")

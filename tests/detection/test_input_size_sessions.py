"""Another ``detector.input_size`` of a model already loaded costs no new ONNX Runtime
session: the embedded NanoDet-m takes any input size, so every size runs on the sessions
the model has (`Detector.resized`). Cameras asking for many distinct sizes (a PUT and
DELETE loop) so cost neither the 0.7-1.7 s of CPU a session load took, nor its memory, nor
its threads; their detections are those of a model loaded at that size."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt
import psutil
import pytest
from support import make_settings

from app.core.metrics import Metrics
from app.detection.detector import Detector
from app.pipeline.detector_sessions import DetectorSessions, DetectorSpec, load_detector

pytestmark = pytest.mark.model

SIZES = (352, 384, 416, 448, 480, 512)


def test_distinct_input_sizes_share_the_model_s_sessions(
    tmp_path: Path, nanodet_path: Path, astronaut: npt.NDArray[np.uint8]
) -> None:
    settings = make_settings(tmp_path, model=nanodet_path, threads=2, inference_workers=2)
    sessions = DetectorSessions(settings, load_detector, Metrics())
    default = DetectorSpec(nanodet_path, None)
    sessions.session(default)
    process = psutil.Process()
    threads, rss = process.num_threads(), process.memory_info().rss
    detectors = {size: sessions.session(DetectorSpec(nanodet_path, size)) for size in SIZES}
    # Six more sizes held at once: no thread more, and far less memory than one session
    # pair per size (each took ~100 MB at these sizes).
    assert process.num_threads() == threads
    assert process.memory_info().rss - rss < 100 * 2**20
    for size, detector in detectors.items():
        assert detector.info.input_size == size
    freed = sessions.keep_only({default})
    assert len(freed) == len(SIZES)


@pytest.mark.parametrize("size", [352, 480])
def test_a_resized_detector_finds_what_one_loaded_at_that_size_finds(
    detector: Detector, nanodet_path: Path, astronaut: npt.NDArray[np.uint8], size: int
) -> None:
    loaded = Detector.from_path(nanodet_path, input_size=size, intra_op_threads=1)
    resized = detector.resized(size)
    want = loaded.detect(astronaut, input_mode="fixed").detections
    got = resized.detect(astronaut, input_mode="fixed").detections
    assert got.labels == want.labels
    assert np.allclose(got.xyxy, want.xyxy, atol=1e-3)
    assert np.allclose(got.confidence, want.confidence, atol=1e-5)


def test_a_size_off_the_model_s_stride_is_refused(detector: Detector) -> None:
    with pytest.raises(ValueError, match="multiple of 32"):
        detector.resized(500)

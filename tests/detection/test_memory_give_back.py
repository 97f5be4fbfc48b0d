"""Memory a peak took comes back: a detector's session arena and buffer pool keep what its
largest frame needed until the process's trimmer asks for it back (after a peak: large
frames, sources stopped), and a pool whose owner is gone is forgotten."""

from __future__ import annotations

import gc
from pathlib import Path

import numpy as np
import psutil
import pytest

from app.core.memory import TRIMMER, Trimmer, malloc_trim
from app.detection.detector import Detector

MIB = 1 << 20
#: every_run: the memory of real session runs is under test.
pytestmark = pytest.mark.every_run


def _rss_mib() -> float:
    gc.collect()
    malloc_trim()
    rss: int = psutil.Process().memory_info().rss
    return rss / MIB


@pytest.mark.skipif(not TRIMMER.supported, reason="needs glibc's malloc_trim")
def test_a_large_frames_memory_goes_back_once_the_trimmer_asks(nanodet_path: Path) -> None:
    detector = Detector.from_path(nanodet_path, intra_op_threads=1)
    small = np.full((360, 640, 3), 90, np.uint8)
    for _ in range(2):
        detector.detect(small, input_mode="native")
    before = _rss_mib()
    detector.detect(np.full((1080, 1920, 3), 90, np.uint8), input_mode="native")
    detector.detect(small, input_mode="native")
    kept = _rss_mib() - before
    assert kept > 100, f"the peak should have been kept by the arena ({kept:.0f} MiB)"
    TRIMMER.give_back_pools()
    left = _rss_mib() - before
    assert left < kept / 4, f"{left:.0f} of {kept:.0f} MiB still held"
    # and the detector works as before
    assert detector.detect(small, input_mode="native").detections.xyxy.shape[1] == 4


def test_the_trimmer_forgets_pools_whose_owner_is_gone_and_survives_a_failing_one() -> None:
    trimmer = Trimmer(enabled=True)
    calls: list[str] = []

    class Pool:
        def __init__(self, name: str, fails: bool = False) -> None:
            self.name, self.fails = name, fails

        def give_back(self) -> None:
            calls.append(self.name)
            if self.fails:
                raise RuntimeError("cannot")

    kept, failing, gone = Pool("kept"), Pool("failing", fails=True), Pool("gone")
    for pool in (failing, kept, gone):
        trimmer.on_trim(pool.give_back)
    del gone, pool
    gc.collect()
    trimmer.give_back_pools()
    assert calls == ["failing", "kept"]

"""Overlapping frames: a lone frame's run keeps every thread, frames that meet in the
session run side by side on a fewer-threads session of the same model, with the same
boxes, and /metrics says which lane each run took."""

from __future__ import annotations

import asyncio
import threading
from pathlib import Path

import numpy as np
import pytest
from scenes import encode, render_person, scene_profile
from support import make_settings

from app.detection.detector import Detector
from app.pipeline.detector_sessions import load_detector, shared_threads
from app.pipeline.options import EstimateOptions
from app.pipeline.service import MeasureService

#: every_run: the two sessions' own runs are compared and counted.
pytestmark = pytest.mark.every_run


@pytest.fixture(scope="module")
def street() -> np.ndarray:
    return render_person(scene_profile(), distance_m=12.0, height_m=1.75)


def test_the_shared_session_finds_the_same_boxes(nanodet_path: Path, street: np.ndarray) -> None:
    det = Detector.from_path(nanodet_path, intra_op_threads=2, shared_threads=1)
    assert det.has_shared_session
    alone = det.finish(job := det.prepare(street), det.infer(job)).detections
    assert "person" in alone.labels
    results: list[object] = [None, None]

    def run(k: int) -> None:  # two frames in the session at once, one on each lane
        job = det.prepare(street)
        results[k] = det.finish(job, det.infer(job, shared=bool(k))).detections

    threads = [threading.Thread(target=run, args=(k,)) for k in range(2)]
    [t.start() for t in threads]
    [t.join() for t in threads]
    for got in results:
        assert got.labels == alone.labels  # type: ignore[attr-defined]
        np.testing.assert_allclose(got.xyxy, alone.xyxy, atol=1e-3)  # type: ignore[attr-defined]
        np.testing.assert_allclose(got.confidence, alone.confidence, atol=1e-5)  # type: ignore[attr-defined]


def test_one_worker_or_one_thread_opens_one_session(tmp_path: Path) -> None:
    assert shared_threads(make_settings(tmp_path, inference_workers=1)) is None
    assert shared_threads(make_settings(tmp_path, inference_workers=2, threads=4)) == 2
    assert shared_threads(make_settings(tmp_path, inference_workers=4, threads=2)) == 1
    assert shared_threads(make_settings(tmp_path, inference_workers=2, threads=1)) == 1


def _lanes(service: MeasureService) -> dict[str, float]:
    return {lane: service.metrics.session_runs.labels(lane)._value.get()
            for lane in ("alone", "shared")}


def test_overlapping_frames_take_the_shared_lane_and_a_lone_frame_does_not(
    calibrations: Path, street: np.ndarray
) -> None:
    # The service's own loader, two workers (the default): a second, one-thread session.
    service = MeasureService(make_settings(calibrations, inference_workers=2, threads=2),
                             loader=load_detector)
    service.load()
    entry = service.resolve("scene")
    assert service.detector_for(entry).has_shared_session  # type: ignore[attr-defined]
    data, options = encode(street), EstimateOptions()

    async def one_by_one(n: int) -> list[dict[str, object]]:
        return [(await service.run_async(data, entry, options)).body for _ in range(n)]

    lone = asyncio.run(one_by_one(3))
    assert _lanes(service) == {"alone": 3, "shared": 0}

    async def together(n: int) -> list[dict[str, object]]:
        runs = [service.run_async(data, entry, options) for _ in range(n)]
        return [m.body for m in await asyncio.gather(*runs)]

    crowd = asyncio.run(together(8))
    lanes = _lanes(service)
    assert lanes["alone"] + lanes["shared"] == 11 and lanes["shared"] >= 1
    heights = {o["height_m"] for body in lone + crowd for o in body["objects"]}  # type: ignore[attr-defined]
    assert len(heights) == 1  # every frame, either lane: the same person, the same height
    service.close()

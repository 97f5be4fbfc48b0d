"""Work no client waits for runs below the service's OS priority (MOHE_BACKGROUND_NICE):
a pulled source's reader thread (reading and decoding every frame), and the measuring of
its frames (their frame threads and their detector run, which takes the shared session so
that a client's frame never waits out its run). A client's frame runs at the service's
own priority, so when both want a core the client's goes first."""

from __future__ import annotations

import asyncio
import contextlib
import os
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import cast

import numpy as np
import numpy.typing as npt
import pytest
from mjpeg import MjpegServer
from pydantic import ValidationError
from scenes import encode, render_person, scene_profile
from support import StandInDetector, make_settings

from app.core.config import Settings
from app.core.metrics import Metrics
from app.detection.detector import Detector, InferenceOutputs, InputPlan, PreparedFrame
from app.pipeline.detector_sessions import DetectorSessions, DetectorSpec, load_detector
from app.pipeline.options import EstimateOptions
from app.pipeline.plan import DetectorLike
from app.pipeline.schedule import lower_this_thread, thread_nice
from app.pipeline.service import MeasureService
from app.sources.worker import SourceWorker

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="per-thread nice is Linux's")

NICE = 7


def _expected(base: int) -> int:
    return min(19, base + NICE)


class NiceRecorder(StandInDetector):
    """The real detector, noting the nice value of the threads that prepare and run each
    frame, and which session each run took; it has a shared session as the service's do."""

    def __init__(self, inner: Detector) -> None:
        super().__init__(inner)
        self.seen: list[tuple[str, int]] = []
        self.planned: list[tuple[tuple[int, int], int]] = []
        self.lock = threading.Lock()

    @property
    def has_shared_session(self) -> bool:
        return True

    def prepare(self, image_bgr: npt.NDArray[np.uint8], *, input_mode: str | None = None,
                conf: float | None = None, regions: npt.ArrayLike | None = None,
                plan: InputPlan | None = None) -> PreparedFrame:
        with self.lock:
            self.seen.append(("prepare", thread_nice()))
        return super().prepare(image_bgr, input_mode=input_mode, conf=conf, regions=regions,
                               plan=plan)

    def plan(self, width: int, height: int, input_mode: str | None = None,
             regions: npt.ArrayLike | None = None) -> InputPlan:
        with self.lock:
            self.planned.append(((width, height), thread_nice()))
        return super().plan(width, height, input_mode, regions)

    def infer(self, job: PreparedFrame, *, shared: bool = False) -> InferenceOutputs:
        with self.lock:
            self.seen.append(("shared" if shared else "alone", thread_nice()))
        return super().infer(job, shared=shared)

    def take(self) -> list[tuple[str, int]]:
        """The stages seen so far, forgotten here."""
        with self.lock:
            seen, self.seen = self.seen, []
        return seen


@contextlib.contextmanager
def _recording_service(calibrations: Path, detector: Detector,
                       nice: int) -> Iterator[tuple[MeasureService, NiceRecorder]]:
    """A loaded service at MOHE_BACKGROUND_NICE ``nice`` whose detector records the nice
    value of every thread that runs a stage; closed on the way out."""
    recorder = NiceRecorder(detector)
    service = MeasureService(make_settings(calibrations, background_nice=nice),
                             loader=lambda spec, s: cast(DetectorLike, recorder))
    service.load()
    try:
        yield service, recorder
    finally:
        service.close()


@pytest.fixture
def mjpeg() -> Iterator[MjpegServer]:
    frame = encode(render_person(scene_profile(scale=0.5), distance_m=7.0, height_m=1.75))
    with MjpegServer([frame], fps=10.0) as server:
        yield server


def test_a_source_reader_thread_runs_below_the_service(mjpeg: MjpegServer) -> None:
    base = thread_nice()
    worker = SourceWorker("gate", mjpeg.url, fps=5.0, nice=NICE).start()
    try:
        deadline = time.monotonic() + 20
        while worker.status.state != "live":
            assert time.monotonic() < deadline, worker.status
            time.sleep(0.05)
        native_id = worker._thread.native_id
        assert native_id is not None
        assert thread_nice(native_id) == _expected(base)
        assert thread_nice() == base  # the caller's own priority is untouched
    finally:
        worker.stop()


def test_source_frames_run_below_the_service_and_client_frames_do_not(
    calibrations: Path, detector: Detector, frame_jpeg: bytes
) -> None:
    frame = render_person(scene_profile(), distance_m=7.0, height_m=1.75)
    base = thread_nice()
    with _recording_service(calibrations, detector, NICE) as (service, recorder):
        entry = service.lookup("scene")

        async def scenario() -> None:
            source = await service.run_async(frame, entry, EstimateOptions(), origin="source")
            assert source.body["objects"]
            source_seen = recorder.take()
            client = await service.run_async(frame_jpeg, entry, EstimateOptions())
            assert client.body["objects"]
            # A source frame alone in the service still takes the shared session, on its own
            # lower-priority threads; a client's frame alone takes the lone one at full
            # priority.
            assert source_seen == [("prepare", _expected(base)), ("shared", _expected(base))]
            assert recorder.take() == [("prepare", base), ("alone", base)]

        asyncio.run(scenario())


def test_background_nice_zero_keeps_source_frames_at_the_service_s_priority(
    calibrations: Path, detector: Detector
) -> None:
    frame = render_person(scene_profile(), distance_m=7.0, height_m=1.75)
    base = thread_nice()
    with _recording_service(calibrations, detector, 0) as (service, recorder):
        asyncio.run(service.run_async(frame, service.lookup("scene"), EstimateOptions(),
                                      origin="source"))
    assert [nice for _, nice in recorder.take()] == [base, base]


def test_a_large_client_frame_decodes_below_the_service_and_an_ordinary_one_does_not(
    calibrations: Path, detector: Detector, frame_jpeg: bytes
) -> None:
    """A frame over 4K UHD (here 5120x2880, a 16:9 upload) is planned, decoded and prepared
    on the lower-priority frame threads: its long decode takes the cores ordinary frames
    leave. Its detector run is an ordinary frame's and keeps the service's priority."""
    large = encode(np.zeros((2880, 5120, 3), np.uint8))
    base = thread_nice()
    with _recording_service(calibrations, detector, NICE) as (service, recorder):
        entry = service.lookup("scene")

        async def scenario() -> None:
            await service.run_async(large, entry, EstimateOptions())
            large_seen = recorder.take()
            await service.run_async(frame_jpeg, entry, EstimateOptions())
            assert large_seen == [("prepare", _expected(base)), ("alone", base)]
            assert ((5120, 2880), _expected(base)) in recorder.planned
            assert recorder.take() == [("prepare", base), ("alone", base)]

        asyncio.run(scenario())


def test_a_session_asked_for_by_a_lower_priority_thread_runs_at_the_service_s(
    tmp_path: Path, nanodet_path: Path
) -> None:
    """ONNX Runtime's threads inherit the priority of the thread that loads their session:
    every session loads on the sessions' own thread, at the service's priority, whoever
    asks (here a thread at the background priority)."""
    settings = make_settings(tmp_path, model=nanodet_path, threads=2, inference_workers=2)
    sessions = DetectorSessions(settings, load_detector, Metrics())
    base = thread_nice()
    before = set(os.listdir("/proc/self/task"))

    def ask() -> None:
        assert lower_this_thread(NICE)
        sessions.session(DetectorSpec(nanodet_path, None))

    asker = threading.Thread(target=ask)
    asker.start()
    asker.join()
    # The asker's own OS thread may outlive its join for a moment: it is not one of them.
    started = [int(t) for t in os.listdir("/proc/self/task")
               if t not in before and int(t) != asker.native_id]
    assert started, "the session's intra-op threads"
    assert [thread_nice(tid) for tid in started] == [base] * len(started)
    sessions.close()


@pytest.mark.parametrize("value", ["20", "-1", "low"])
def test_an_unusable_background_nice_is_refused_naming_the_setting(
    value: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MOHE_BACKGROUND_NICE", value)
    with pytest.raises(ValidationError, match="MOHE_BACKGROUND_NICE"):
        Settings(_env_file=None)
    monkeypatch.setenv("MOHE_BACKGROUND_NICE", "0")
    assert Settings(_env_file=None).background_nice == 0

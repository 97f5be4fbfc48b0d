"""A frame's stages hand themselves from thread to thread: the event loop hands a frame off
once and gets its answer once, a cancelled caller still waits for the hop in flight, and a
failing hop ends the frame with its error."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable, Generator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import pytest
from scenes import render_person, scene_profile
from support import make_settings

from app.detection.detector import Detector
from app.pipeline.handoff import Hop, drive
from app.pipeline.options import EstimateOptions
from app.pipeline.service import MeasureService


def _count_loop_wakeups(loop: asyncio.AbstractEventLoop) -> list[int]:
    """Counts the callbacks other threads hand the loop (each wakes it up)."""
    calls = [0]
    original = loop.call_soon_threadsafe

    def counting(callback: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        calls[0] += 1
        return original(callback, *args, **kwargs)

    loop.call_soon_threadsafe = counting  # type: ignore[method-assign, assignment]
    return calls


def test_a_frame_wakes_the_event_loop_once(calibrations: Path, detector: Detector) -> None:
    # Decode, session run, post-processing and the answer: the threads pass the frame on,
    # the loop is woken for its answer only (not after every stage).
    service = MeasureService(make_settings(calibrations), loader=lambda spec, s: detector)
    service.load()
    profile = scene_profile()
    frame = render_person(profile, distance_m=8.0, height_m=1.75)
    ok, jpeg = cv2.imencode(".jpg", frame)
    assert ok
    entry = service.resolve(profile)
    options = EstimateOptions(classes=("person",))

    async def one() -> tuple[int, Any]:
        calls = _count_loop_wakeups(asyncio.get_running_loop())
        measured = await service.run_async(jpeg.tobytes(), entry, options)
        return calls[0], measured

    try:
        wakeups, measured = asyncio.run(one())
        sync = service.run(jpeg.tobytes(), entry, options)
    finally:
        service.close()
    assert wakeups == 1
    assert [o["height_m"] for o in measured.body["objects"]] == \
        [o["height_m"] for o in sync.body["objects"]]
    assert measured.body["objects"][0]["height_m"] == pytest.approx(1.75, rel=0.05)


def _stages(log: list[str], a: ThreadPoolExecutor, b: ThreadPoolExecutor,
            gate: threading.Event | None = None) -> Generator[Hop, Any, str]:
    def work(name: str) -> Callable[[], str]:
        def run() -> str:
            if gate is not None and name == "infer":
                gate.wait(5.0)
            log.append(f"{name}@{threading.current_thread().name.split('_')[0]}")
            return name
        return run

    try:
        first = yield a, work("prepare")
        second = yield b, work("infer")
        third = yield a, work("finish")
        fourth = yield a, work("answer")
        return "+".join((first, second, third, fourth))
    except GeneratorExit:
        log.append("closed")
        raise


def test_hops_of_one_executor_run_on_in_a_row() -> None:
    log: list[str] = []
    with ThreadPoolExecutor(1, "frame") as a, ThreadPoolExecutor(1, "infer") as b:
        assert asyncio.run(drive(_stages(log, a, b))) == "prepare+infer+finish+answer"
    assert log == ["prepare@frame", "infer@infer", "finish@frame", "answer@frame"]


def test_a_cancelled_caller_waits_for_the_hop_in_flight_and_the_rest_never_runs() -> None:
    # A client that leaves during the session run: the run ends before the caller hears
    # of the cancellation (its slot still held), and no later stage runs.
    log: list[str] = []
    gate = threading.Event()

    async def scenario() -> None:
        with ThreadPoolExecutor(1, "frame") as a, ThreadPoolExecutor(1, "infer") as b:
            task = asyncio.create_task(drive(_stages(log, a, b, gate)))
            while "prepare@frame" not in log:
                await asyncio.sleep(0.005)
            task.cancel()
            for _ in range(10):
                await asyncio.sleep(0.005)
            assert not task.done(), "the caller must wait for the session run"
            gate.set()
            with pytest.raises(asyncio.CancelledError):
                await task
            assert log == ["prepare@frame", "infer@infer", "closed"]

    asyncio.run(scenario())
    time.sleep(0.05)
    assert log == ["prepare@frame", "infer@infer", "closed"]


def test_a_failing_hop_ends_the_frame_with_its_error() -> None:
    log: list[str] = []

    def stages(a: ThreadPoolExecutor) -> Generator[Hop, Any, str]:
        def boom() -> str:
            raise RuntimeError("the session failed")

        try:
            yield a, boom
            log.append("went on")
            return "answer"
        finally:
            log.append("closed")

    with ThreadPoolExecutor(1, "frame") as a, \
            pytest.raises(RuntimeError, match="the session failed"):
        asyncio.run(drive(stages(a)))
    assert log == ["closed"]


def test_a_stage_that_raises_stop_iteration_fails_the_frame_instead_of_ending_it() -> None:
    def stages(a: ThreadPoolExecutor) -> Generator[Hop, Any, str]:
        def stray() -> str:
            raise StopIteration("from inside a stage")

        yield a, lambda: "prepared"
        yield a, stray  # the same executor: runs on the thread that ran the first hop
        return "answer"

    with ThreadPoolExecutor(1, "frame") as a, \
            pytest.raises(RuntimeError, match="a stage raised StopIteration"):
        asyncio.run(drive(stages(a)))

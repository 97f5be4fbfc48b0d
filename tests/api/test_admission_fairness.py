"""Frames of other clients do not hold up a client's frame: one address's many waiting
frames are served in turn with the others' (a client waits behind at most one frame per
other address), and a large frame (a 50 MP upload on a stream, say) waits for the
decoded-pixel budget (MOHE_MAX_PIXELS) on its own, so another client's ordinary frame is
admitted and measured at once instead of queueing behind every large frame ahead of it."""

from __future__ import annotations

import asyncio
import threading
import time
from pathlib import Path
from typing import cast

import cv2
import numpy as np
import numpy.typing as npt
from scenes import render_person, scene_profile
from support import StandInDetector, make_settings

from app.detection.detector import Detector, InputPlan, PreparedFrame
from app.geometry.band import MAX_GRID_SIDE, SAMPLE_STEP_PX, grid_step
from app.pipeline.frame_service import ORDINARY_FRAME_PX
from app.pipeline.guided import guided_regions
from app.pipeline.options import EstimateOptions
from app.pipeline.plan import DetectorLike
from app.pipeline.schedule import CLIENT, FrameScheduler
from app.pipeline.service import MeasureService

LARGE = (5120, 2880)  # 14.7 MP, the scene camera's 16:9; two do not fit a 20 MP budget


class HeldLargeFrames(StandInDetector):
    """Holds the preparation of every frame wider than 4K until ``release`` is set."""

    def __init__(self, inner: Detector) -> None:
        super().__init__(inner)
        self.release = threading.Event()
        self.held = 0

    def prepare(self, image_bgr: npt.NDArray[np.uint8], *, input_mode: str | None = None,
                conf: float | None = None, regions: npt.ArrayLike | None = None,
                plan: InputPlan | None = None) -> PreparedFrame:
        if image_bgr.shape[1] > 3840:
            self.held += 1
            assert self.release.wait(timeout=60), "the large frames were never released"
        return super().prepare(image_bgr, input_mode=input_mode, conf=conf, regions=regions,
                               plan=plan)


def test_an_ordinary_frame_is_measured_while_large_frames_hold_and_wait_for_the_budget(
    calibrations: Path, detector: Detector, frame_jpeg: bytes
) -> None:
    assert LARGE[0] * LARGE[1] > ORDINARY_FRAME_PX
    held = HeldLargeFrames(detector)
    service = MeasureService(make_settings(calibrations, max_pixels=20_000_000),
                             loader=lambda spec, s: cast(DetectorLike, held))
    service.load()
    entry = service.lookup("scene")
    large = np.ascontiguousarray(np.broadcast_to(
        render_person(scene_profile(), distance_m=7.0, height_m=1.75)[:1, :1], (*LARGE[::-1], 3)
    ))
    order: list[str] = []

    async def scenario() -> None:
        async def run(name: str, frame: bytes | npt.NDArray[np.uint8]) -> None:
            await service.run_async(frame, entry, EstimateOptions())
            order.append(name)

        first = asyncio.create_task(run("large-1", large))
        while held.held == 0:  # the first large frame is in the pipeline, holding its pixels
            await asyncio.sleep(0.01)
        others = [asyncio.create_task(run(f"large-{k}", large)) for k in (2, 3)]
        await asyncio.sleep(0.05)  # both wait for the pixel budget
        # Another client's ordinary frame: measured while every large frame is held.
        await asyncio.wait_for(run("ordinary", frame_jpeg), timeout=60)
        assert held.held == 1
        held.release.set()
        await asyncio.gather(first, *others)

    try:
        asyncio.run(scenario())
    finally:
        held.release.set()
        service.close()
    assert order[0] == "ordinary"
    assert sorted(order[1:]) == ["large-1", "large-2", "large-3"]
    # The large frames waited for the budget without holding the admission slots.
    assert service.admission.admitted == {"client": 0, "source": 0}


def test_a_client_waits_behind_one_frame_per_other_address_not_behind_a_flood() -> None:
    """Address A keeps both slots and 6 more frames waiting; B's frame, arriving last, gets
    the first slot released, and A's frames share the rest in turn with C's."""
    scheduler = FrameScheduler(2)
    order: list[str] = []

    async def scenario() -> None:
        gates: dict[str, asyncio.Event] = {}

        async def frame(address: str, name: str) -> None:
            CLIENT.set(address)
            async with scheduler.slot("client"):
                order.append(name)
                gate = gates[name] = asyncio.Event()
                await gate.wait()

        tasks = [asyncio.create_task(frame("10.0.0.1", f"a{k}")) for k in range(8)]
        while scheduler.waiting("client") < 6:
            await asyncio.sleep(0)
        tasks.append(asyncio.create_task(frame("10.0.0.2", "b")))
        tasks.append(asyncio.create_task(frame("10.0.0.3", "c")))
        while scheduler.waiting("client") < 8:
            await asyncio.sleep(0)
        for released in range(10):  # the oldest admitted frame ends, then the next
            while len(order) < min(10, released + 2) or order[released] not in gates:
                await asyncio.sleep(0)
            gates[order[released]].set()
        await asyncio.gather(*tasks)

    asyncio.run(scenario())
    assert order[:2] == ["a0", "a1"]
    assert set(order[2:4]) == {"b", "c"}  # the first two slots released go to B and C
    assert order[4:] == [f"a{k}" for k in range(2, 8)]
    assert scheduler.admitted == {"client": 0, "source": 0}


def test_planning_a_large_frame_of_a_new_size_holds_neither_the_loop_nor_the_cores(
    calibrations: Path, detector: Detector
) -> None:
    """A 9424x5301 PNG (50 MP, 155 KB on the wire) of a size never planned before: its
    guided band is sampled as coarsely as a 1920-px frame's (it took 15 s on the finer
    grid), on a worker thread, while the event loop goes on ticking."""
    service = MeasureService(make_settings(calibrations), loader=lambda spec, s: detector)
    service.load()
    entry = service.lookup("scene")
    ok, png = cv2.imencode(".png", np.zeros((5301, 9424, 3), np.uint8))
    assert ok
    gaps: list[float] = []

    async def scenario() -> None:
        measuring = asyncio.create_task(service.run_async(bytes(png), entry, EstimateOptions()))
        last = time.perf_counter()
        while not measuring.done():
            await asyncio.sleep(0.01)
            now = time.perf_counter()
            gaps.append(now - last)
            last = now
        await measuring

    try:
        asyncio.run(scenario())
    finally:
        service.close()
    assert max(gaps) < 2.0, f"the event loop stood still for {max(gaps):.1f} s"
    assert grid_step((9424, 5301), SAMPLE_STEP_PX) * MAX_GRID_SIDE >= 9424


def test_a_large_frames_band_is_the_cameras_band_scaled() -> None:
    """The coarser grid plans the same band, to a few of its samples, as the camera's size."""
    geometry = scene_profile().geometry()
    small = guided_regions(geometry, 1280, 720, 416, 0.3, max_height_m=2.0)
    large = guided_regions(geometry, 9600, 5400, 416, 0.3, max_height_m=2.0)
    assert small.shape == large.shape == (1, 4)
    step = grid_step((9600, 5400), SAMPLE_STEP_PX)
    assert np.abs(large / 7.5 - small).max() <= 2 * step / 7.5 + 2

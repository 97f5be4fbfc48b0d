"""The guard's pieces on their own: run_to_completion under cancellation, stream slots, the
request log's escaping, and what a camera in error shows."""

from __future__ import annotations

import asyncio
import json
import logging
import threading
from pathlib import Path

import pytest
from scenes import scene_profile
from support import make_settings, serving

from app.api.app import create_app
from app.api.guard import StreamSlots, TooManyStreams
from app.camera.store import save_profile
from app.core.inflight import PixelBudget, run_to_completion
from app.detection.detector import Detector


def test_a_cancelled_caller_keeps_its_slot_until_the_thread_is_done() -> None:
    # A client that leaves mid-decode: its task is cancelled, but the decode thread still
    # holds the frame, so the admission slot must stay taken until that thread returns.
    started, release, finished = threading.Event(), threading.Event(), threading.Event()

    def decode() -> str:
        started.set()
        release.wait(timeout=30)
        finished.set()
        return "pixels"

    async def scenario() -> tuple[bool, bool, bool]:
        slot = asyncio.Semaphore(1)

        async def request() -> None:
            async with slot:
                await run_to_completion(None, decode)

        task = asyncio.create_task(request())
        assert await asyncio.to_thread(started.wait, 30), "the decode thread never started"
        task.cancel()
        for _ in range(10):  # the cancellation is delivered; a released slot would show now
            await asyncio.sleep(0)
        held_while_decoding = slot.locked() and not task.done() and not finished.is_set()
        release.set()
        with pytest.raises(asyncio.CancelledError):
            await task
        return held_while_decoding, finished.is_set(), slot.locked()

    held, done, still_locked = asyncio.run(scenario())
    assert held, "the slot was released while the decode thread still ran"
    assert done and not still_locked


def test_run_to_completion_passes_results_and_errors() -> None:
    async def scenario() -> str:
        with pytest.raises(ZeroDivisionError):
            await run_to_completion(None, lambda: 1 // 0)
        return await run_to_completion(None, lambda: "ok")

    assert asyncio.run(scenario()) == "ok"


def test_pixel_budget_lets_one_huge_frame_in_at_a_time() -> None:
    async def scenario() -> list[str]:
        budget = PixelBudget(50_000_000)
        order: list[str] = []

        async def frame(name: str, pixels: int, hold_s: float) -> None:
            async with budget.hold(pixels):
                order.append(f"{name} in")
                await asyncio.sleep(hold_s)
                order.append(f"{name} out")

        await asyncio.gather(frame("a", 49_000_000, 0.1), frame("b", 49_000_000, 0.0),
                             frame("small", 1_000_000, 0.0))
        assert budget.used == 0
        return order

    order = asyncio.run(scenario())
    # The second huge frame waits for the first; the small one, though it would fit, waits
    # its turn behind it (first come, first served: no starving the large one).
    assert order.index("b in") > order.index("a out")
    assert order.index("small in") > order.index("b in")


def test_stream_slots_per_address_then_overall() -> None:
    slots = StreamSlots(total=3, per_client=2)
    slots.take("10.0.0.1")
    slots.take("10.0.0.1")
    with pytest.raises(TooManyStreams) as info:
        slots.take("10.0.0.1")
    assert info.value.status == 429
    slots.take("10.0.0.2")
    with pytest.raises(TooManyStreams) as info:
        slots.take("10.0.0.3")
    assert info.value.status == 503
    slots.give_back("10.0.0.1")
    slots.take("10.0.0.3")
    assert dict(slots.open) == {"10.0.0.1": 1, "10.0.0.2": 1, "10.0.0.3": 1}


@pytest.fixture
def broken_folder(tmp_path: Path) -> Path:
    folder = tmp_path / "profiles"
    folder.mkdir()
    save_profile(scene_profile(), folder / "scene.json")
    (folder / "broken.json").write_text("[1, 2]")  # valid JSON, not a profile object
    return folder


def test_request_log_cannot_be_forged(
    broken_folder: Path, detector: Detector, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="mohe")
    app = create_app(make_settings(broken_folder), loader=lambda spec, s: detector)
    with serving(app) as client:
        client.get("/healthz%0Arequest_id=forged GET /admin 200 1.0ms")
        client.get("/x%00y%0D%1B[31m")
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("request_id=")]
    forged = [line for line in lines if "forged" in line or "x" in line.split()[2]]
    assert len(forged) == 2
    for line in forged:
        assert "\n" not in line and "\r" not in line and "\x00" not in line and "\x1b" not in line
    assert any("\\n" in line for line in forged) and any("\\x00" in line for line in forged)


def test_a_camera_in_error_shows_why_but_not_where(
    broken_folder: Path, detector: Detector
) -> None:
    app = create_app(make_settings(broken_folder), loader=lambda spec, s: detector)
    with serving(app) as client:
        cameras = client.get("/cameras").json()["cameras"]
    broken = next(c for c in cameras if c["id"] == "broken")
    assert broken["status"] == "error" and "broken.json" in broken["error"]
    assert str(broken_folder) not in json.dumps(cameras)

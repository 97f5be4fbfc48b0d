"""Pulled sources against the service's limits and its clients: a source frame is admitted
as an upload of its size would be (refused, counted, the source in ``error``), at most
MOHE_MAX_SOURCES run, a source that cannot keep its fps shows ``behind``, and a client's
frame is admitted before the source frames queued ahead of it."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
from fastapi import FastAPI
from mjpeg import MjpegServer
from pulled import source_threads, until, with_source
from scenes import encode, render_person, scene_profile
from support import StandInDetector, live_server, make_settings, wait_until
from videos import walking_person_frames, write_video

from app.camera.profile import SourceOptions
from app.detection.detector import Detector
from app.pipeline.options import EstimateOptions
from app.pipeline.schedule import FrameScheduler, Origin
from app.pipeline.service import MeasureService

#: The cameras pulling `walk`: the scene camera at 640×360 (how many sources run and how far
#: one falls behind are under test, not the frame size; a quarter of the pixels to decode).
SMALL = scene_profile(scale=0.5)


@pytest.fixture(scope="module")
def walk(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """12 frames at 25 fps of a 1.75 m person walking from 10 m to 7 m, by `SMALL`."""
    return write_video(tmp_path_factory.mktemp("video") / "walk.mp4",
                       walking_person_frames(profile=SMALL), 25)


def _profile_with_source(camera: str, url: str, **options: Any) -> dict[str, Any]:
    profile = SMALL.model_copy(
        update={"id": camera, "source": SourceOptions(url=url, **options).model_dump()}
    )
    return profile.model_dump(mode="json")


# --- admission of source frames ----------------------------------------------------------------

@pytest.mark.parametrize(("size", "limits", "reason"), [
    ((1920, 1080), {"max_pixels": 2_000_000}, "MOHE_MAX_PIXELS"),
    ((1280, 720), {"max_work_mpx": 0.05}, "MOHE_MAX_WORK_MPX"),
    ((640, 640), {}, "does not fit camera 'gate'"),
], ids=["pixels", "work", "aspect"])
def test_a_source_frame_over_a_limit_is_refused_counted_and_its_source_stops_in_error(
    calibrations: Path, app_for: Callable[..., FastAPI], detector: Detector,
    frame_jpeg: bytes, size: tuple[int, int], limits: dict[str, Any], reason: str,
) -> None:
    frame = cv2.resize(render_person(scene_profile(), distance_m=7.0, height_m=1.75), size)
    stand_in = StandInDetector(detector)
    with MjpegServer([encode(frame)], fps=10) as camera:
        with_source(calibrations, "gate", camera.url, fps=5)
        app = app_for(loader=lambda spec, settings: stand_in, **limits)
        with live_server(app) as url, httpx.Client(base_url=url, timeout=30) as http:
            runs_before = stand_in.runs  # the warm-up's
            body = until(http, "gate", lambda s: s["state"] == "error")
            source = body["source"]
            width, height = size
            assert source["reason"].startswith(f"frame {width}x{height} refused: ")
            assert reason in source["reason"]
            assert source["frames_refused"] == 1 and source["frames_measured"] == 0
            assert source["retry_in_s"] is None
            assert stand_in.runs == runs_before  # refused before any detector work
            metrics = http.get("/metrics").text
            assert 'mohe_source_frames_total{camera="gate",outcome="refused"} 1.0' in metrics
            assert 'mohe_source_state{camera="gate",state="error"} 1.0' in metrics
            # the reader is gone (so no frame can be refused after it), the rest of the
            # service serves on
            wait_until(lambda: source_threads() == 0, "the source reader never stopped", 10)
            assert http.get("/cameras/gate").json()["source"]["frames_refused"] == 1
            r = http.post("/estimate?camera=scene", content=frame_jpeg,
                          headers={"Content-Type": "image/jpeg"})
            assert r.status_code == (413 if "max_work_mpx" in limits else 200)
            assert http.delete("/cameras/gate").status_code in (200, 204)
            assert http.get("/cameras/gate").status_code == 404


# --- MOHE_MAX_SOURCES --------------------------------------------------------------------------

@pytest.mark.slow
def test_a_source_beyond_max_sources_waits_in_error_and_starts_when_one_is_deleted(
    calibrations: Path, app_for: Callable[..., FastAPI], walk: Path
) -> None:
    with_source(calibrations, "lobby", str(walk), profile=SMALL, loop=True, fps=2)
    with live_server(app_for(max_sources=1, source_dirs=[walk.parent])) as url, \
            httpx.Client(base_url=url, timeout=30) as http:
        until(http, "lobby", lambda s: s["state"] in ("live", "behind"))
        r = http.put("/cameras/yard", json=_profile_with_source("yard", str(walk), loop=True,
                                                                 fps=2))
        assert r.status_code in (200, 201)
        source = until(http, "yard", lambda s: s["state"] == "error")["source"]
        assert "MOHE_MAX_SOURCES" in source["reason"] and "1 pulled sources" in source["reason"]
        assert source_threads() == 1
        # two more frames of the running source (a second of its clock at 2 fps): the waiting
        # one has read nothing meanwhile
        read = http.get("/cameras/lobby").json()["source"]["frames_read"]
        until(http, "lobby", lambda s: s["frames_read"] >= read + 2)
        yard = http.get("/cameras/yard").json()
        assert yard["source"]["frames_read"] == 0 and yard["frames_processed"] == 0
        assert http.get("/cameras/lobby").json()["source"]["state"] in ("live", "behind")
        # room again: the waiting source starts
        assert http.delete("/cameras/lobby").status_code in (200, 204)
        until(http, "yard", lambda s: s["state"] in ("live", "behind")
               and s["frames_measured"] > 0)
        assert source_threads() == 1
        assert http.delete("/cameras/yard").status_code in (200, 204)
        wait_until(lambda: source_threads() == 0, "the source reader never stopped", 15)


def test_max_sources_zero_starts_no_source(
    calibrations: Path, app_for: Callable[..., FastAPI], walk: Path
) -> None:
    with_source(calibrations, "lobby", str(walk), profile=SMALL, loop=True, fps=2)
    with live_server(app_for(max_sources=0, source_dirs=[walk.parent])) as url, \
            httpx.Client(base_url=url, timeout=30) as http:
        source = until(http, "lobby", lambda s: s["state"] == "error")["source"]
        assert "MOHE_MAX_SOURCES" in source["reason"]
        assert source_threads() == 0


def test_max_sources_must_not_be_negative(calibrations: Path) -> None:
    with pytest.raises(ValueError, match="max_sources"):
        make_settings(calibrations, max_sources=-1)


# --- behind ------------------------------------------------------------------------------------

@pytest.mark.slow
def test_a_source_that_cannot_keep_its_fps_is_behind_and_one_that_can_is_live(
    calibrations: Path, app_for: Callable[..., FastAPI], detector: Detector, walk: Path
) -> None:
    slow = StandInDetector(detector, delay_s=0.25)  # at most 4 frames/s, whatever the CPU
    with_source(calibrations, "fast", str(walk), profile=SMALL, loop=True, fps=25)
    with_source(calibrations, "calm", str(walk), profile=SMALL, loop=True, fps=0.25)
    app = app_for(loader=lambda spec, settings: slow, source_dirs=[walk.parent])
    with live_server(app) as url, \
            httpx.Client(base_url=url, timeout=30) as http:
        fast = until(http, "fast", lambda s: s["state"] == "behind")["source"]
        assert fast["fps_achieved"] is not None and fast["fps_achieved"] < 10
        # the newest frame is measured, none queued: far more frames read than measured
        assert fast["frames_skipped"] > fast["frames_measured"]
        # 4 s between frames: on time even on a loaded machine, never behind
        calm = until(http, "calm", lambda s: s["frames_measured"] >= 4)["source"]
        assert calm["state"] == "live"
        metrics = http.get("/metrics").text
        assert 'mohe_source_state{camera="fast",state="behind"} 1.0' in metrics


# --- the scheduler -----------------------------------------------------------------------------

async def _settle() -> None:
    for _ in range(5):
        await asyncio.sleep(0)


def test_a_client_is_admitted_before_the_source_frames_queued_ahead_of_it() -> None:
    async def scenario() -> list[Origin]:
        scheduler = FrameScheduler(3, source_slots=2)
        release = {origin: asyncio.Event() for origin in ("client", "source")}

        async def frame(origin: Origin) -> None:
            async with scheduler.slot(origin):
                await release[origin].wait()

        sources = [asyncio.create_task(frame("source")) for _ in range(10)]
        await _settle()
        assert scheduler.admitted == {"client": 0, "source": 2}
        assert scheduler.waiting("source") == 8
        # a slot is kept for clients: the first client goes in at once
        first = asyncio.create_task(frame("client"))
        await _settle()
        assert scheduler.admitted == {"client": 1, "source": 2}
        # every slot taken: the next client waits, behind 8 source frames in the queue
        second = asyncio.create_task(frame("client"))
        await _settle()
        assert scheduler.waiting("client") == 1
        release["source"].set()  # one source frame ends: the slot goes to the client
        await asyncio.gather(*sources, return_exceptions=True)
        release["client"].set()
        await asyncio.gather(first, second)
        return list(scheduler.history)

    history = asyncio.run(scenario())
    assert history[:4] == ["source", "source", "client", "client"]
    assert history.count("source") == 10


def test_a_flood_of_clients_slows_sources_but_never_stops_them() -> None:
    async def scenario() -> list[Origin]:
        scheduler = FrameScheduler(1, client_burst=3)
        gate = asyncio.Event()

        async def frame(origin: Origin) -> None:
            async with scheduler.slot(origin):
                await gate.wait()

        held = asyncio.create_task(frame("client"))
        await _settle()
        tasks = [asyncio.create_task(frame("source")) for _ in range(2)]
        await _settle()
        tasks += [asyncio.create_task(frame("client")) for _ in range(8)]
        await _settle()
        gate.set()
        await asyncio.gather(held, *tasks)
        return list(scheduler.history)

    history = asyncio.run(scenario())
    # 3 clients in a row at most while a source frame waits, then one source frame
    assert history == ["client", "client", "client", "client", "source",
                       "client", "client", "client", "source", "client", "client"]


def test_a_cancelled_waiter_gives_its_turn_on() -> None:
    async def scenario() -> dict[Origin, int]:
        scheduler = FrameScheduler(1)
        gate = asyncio.Event()

        async def frame(origin: Origin) -> None:
            async with scheduler.slot(origin):
                await gate.wait()

        held = asyncio.create_task(frame("source"))
        await _settle()
        gone = asyncio.create_task(frame("client"))
        after = asyncio.create_task(frame("source"))
        await _settle()
        gone.cancel()
        gate.set()
        await asyncio.gather(held, after)
        assert gone.cancelled()
        return scheduler.admitted

    assert asyncio.run(scenario()) == {"client": 0, "source": 0}


def test_the_service_admits_a_client_frame_before_queued_source_frames(
    calibrations: Path, detector: Detector, frame_jpeg: bytes
) -> None:
    """Real frames through `MeasureService.run_async`: with every source frame's detector
    run held, a client's frame is admitted at once and measured before the queued ones."""
    gated = StandInDetector(detector, gated=True)
    service = MeasureService(make_settings(calibrations, inference_workers=1),
                             loader=lambda spec, s: gated)
    service.load()
    entry = service.lookup("scene")
    bgr = np.ascontiguousarray(render_person(scene_profile(), distance_m=7.0, height_m=1.75))
    done: list[str] = []

    async def scenario() -> None:
        async def source(k: int) -> None:
            await service.run_async(bgr, entry, EstimateOptions(), origin="source")
            done.append(f"source-{k}")

        async def client() -> None:
            await service.run_async(frame_jpeg, entry, EstimateOptions())
            done.append("client")

        sources = [asyncio.create_task(source(k)) for k in range(6)]
        while service.admission.waiting("source") < 5:
            await asyncio.sleep(0.01)
        waiter = asyncio.create_task(client())
        while service.admission.admitted["client"] == 0:
            await asyncio.sleep(0.01)
        gated.gate.set()
        await asyncio.gather(waiter, *sources)

    try:
        asyncio.run(scenario())
    finally:
        service.close()
    assert list(service.admission.history)[:2] == ["source", "client"]
    assert done.index("client") <= 1  # at most behind the one source frame admitted before
    assert len(done) == 7


def test_a_decoded_frame_is_admitted_as_an_upload_of_its_size(
    calibrations: Path, detector: Detector
) -> None:
    service = MeasureService(make_settings(calibrations, max_pixels=1_000_000),
                             loader=lambda spec, s: detector)
    service.load()
    entry = service.lookup("scene")
    huge = np.zeros((1080, 1920, 3), np.uint8)
    from app.core.errors import PayloadTooLarge

    try:
        with pytest.raises(PayloadTooLarge, match="MOHE_MAX_PIXELS"):
            asyncio.run(service.run_async(huge, entry, EstimateOptions(), origin="source"))
    finally:
        service.close()
    assert not service.admission.history  # refused before it waited for a slot

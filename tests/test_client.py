"""app.client against a real uvicorn on loopback: sync, async and the stream helper."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from app.client import AsyncMoheClient, MoheAPIError, MoheClient


def test_sync_client(url: str, frame_jpeg: bytes, tmp_path: Path) -> None:
    path = tmp_path / "frame.jpg"
    path.write_bytes(frame_jpeg)
    with MoheClient(url) as client:
        client.wait_ready()
        from_path = client.estimate(path, camera="scene")
        from_bytes = client.estimate(frame_jpeg, camera="scene", classes=["person"], conf=0.3)
        jpeg, annotated = client.estimate_annotated(path)
        assert {c.id for c in client.cameras().cameras} == {"scene", "mohe-paper-00"}
        assert client.camera("scene").frames_processed == 3
        assert client.latest("scene").camera == "scene"
        with pytest.raises(MoheAPIError) as info:
            client.estimate(frame_jpeg, camera="nope")
    assert info.value.status == 404 and info.value.code == "unknown_camera"
    heights = [max(r.objects, key=lambda o: o.confidence).height_m
               for r in (from_path, from_bytes, annotated)]
    assert heights[0] == heights[1] == heights[2] == pytest.approx(1.75, rel=0.05)
    assert cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR).shape == (720, 1280, 3)


def test_stream_helper(url: str, frame_jpeg: bytes) -> None:
    with MoheClient(url) as client, client.stream(camera="scene", method="mohe") as session:
        session.send(frame_jpeg, seq=41)
        result = session.recv(timeout=30)
    assert result.seq == 41 and result.error is None
    assert result.frame is not None and result.frame.method == "mohe"


def test_async_client_has_every_method_of_the_sync_one(url: str, frame_jpeg: bytes) -> None:
    async def go() -> tuple[Any, ...]:
        async with AsyncMoheClient(url) as client:
            await client.wait_ready()
            one = await client.estimate(frame_jpeg, camera="scene")
            jpeg, annotated = await client.estimate_annotated(frame_jpeg, camera="scene")
            cameras = await client.cameras()
            camera = await client.camera("scene")
            latest = await client.latest("scene")
            async with client.stream(camera="scene") as session:
                await session.send(frame_jpeg)
                streamed = await session.recv(timeout=30)
            with pytest.raises(MoheAPIError) as info:
                await client.latest("nope")
            return one, annotated, cameras, camera, latest, streamed, info.value, jpeg

    one, annotated, cameras, camera, latest, streamed, error, jpeg = asyncio.run(go())
    public = {n for n in dir(MoheClient) if not n.startswith("_")} - {"close"}
    assert public == {n for n in dir(AsyncMoheClient) if not n.startswith("_")} - {"aclose"}
    assert streamed.seq == 1 and streamed.frame is not None
    heights = [o.height_m for o in one.objects]
    assert heights == [o.height_m for o in streamed.frame.objects]
    assert heights == [o.height_m for o in annotated.objects]
    assert heights == [o.height_m for o in latest.objects]
    assert {c.id for c in cameras.cameras} == {"scene", "mohe-paper-00"}
    assert camera.frames_processed == 2 and error.status == 404
    assert jpeg[:2] == b"\xff\xd8"


def test_stream_errors_come_back_as_error_results(url: str) -> None:
    with MoheClient(url) as client, client.stream(camera="scene") as session:
        session.send(b"not an image", seq=7)
        result = session.recv(timeout=30)
    assert result.seq == 7 and result.frame is None
    assert result.error is not None and result.error.error == "not_an_image"


def test_measure_gives_the_height_of_an_estimates_own_points(url: str, frame_jpeg: bytes) -> None:
    with MoheClient(url) as client:
        client.wait_ready()
        result = client.estimate(frame_jpeg, camera="scene")
        person = max(result.objects, key=lambda o: o.confidence)
        pair = (person.head_px, person.foot_px)
        measured = client.measure([pair], camera="scene", method=result.method)
        with pytest.raises(MoheAPIError) as info:
            client.measure([pair], camera="nope")

    async def go() -> Any:
        async with AsyncMoheClient(url) as client:
            return await client.measure([pair, pair], camera="scene", frame_size=(640, 360))

    halved = asyncio.run(go())
    assert measured.camera == "scene" and len(measured.objects) == 1
    assert measured.objects[0].height_m == pytest.approx(person.height_m, abs=1e-6)
    assert info.value.status == 404
    # The same pixels read as pixels of a half-size frame: a different, finite height.
    assert len(halved.objects) == 2 and halved.objects[0].height_m is not None
    assert halved.objects[0].height_m != pytest.approx(person.height_m, abs=1e-3)

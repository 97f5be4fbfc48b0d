"""WS /stream on a real uvicorn over loopback: results, latest-frame-wins, errors, closes."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
from fastapi import FastAPI
from scenes import encode
from support import StandInDetector, live_server
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from app.core.config import Settings
from app.detection.detector import Detector
from app.pipeline.detector_sessions import DetectorSpec


@pytest.fixture
def slow_url(app_for: Callable[..., FastAPI], detector: Detector) -> Iterator[str]:
    def loader(spec: DetectorSpec, settings: Settings) -> StandInDetector:
        return StandInDetector(detector, delay_s=0.5)

    with live_server(app_for(loader=loader)) as url:
        yield url


@pytest.fixture(scope="module")
def url(module_app_for: Callable[..., FastAPI]) -> Iterator[str]:
    """One server for the tests that only stream to it (each on a connection of its own)."""
    with live_server(module_app_for(stream_max_message_mb=0.5)) as base:
        yield base


def _ws(base: str, query: str = "camera=scene") -> ClientConnection:
    return connect(base.replace("http://", "ws://") + f"/stream?{query}", max_size=None,
                   open_timeout=10)


def _recv(ws: ClientConnection, timeout: float = 30.0) -> dict[str, Any]:
    message: dict[str, Any] = json.loads(ws.recv(timeout=timeout))
    return message


def _until(test: Callable[[], bool], what: str, timeout_s: float = 30.0) -> None:
    """Wait for ``test()`` (a condition the server reaches, not a length of time)."""
    deadline = time.monotonic() + timeout_s
    while not test():
        assert time.monotonic() < deadline, what
        time.sleep(0.005)


def test_each_frame_gets_heights(url: str, frame_jpeg: bytes) -> None:
    with _ws(url) as ws:
        ws.send(frame_jpeg)
        first = _recv(ws)
        ws.send(frame_jpeg)
        second = _recv(ws)
    assert (first["seq"], second["seq"]) == (1, 2)
    assert first["dropped"] == 0
    person = max(first["objects"], key=lambda o: o["confidence"])
    assert person["label"] == "person"
    assert person["height_m"] == pytest.approx(1.75, rel=0.05)
    assert first["timings_ms"]["inference"] > 0
    # The per-track seam: a stable track with a robust height across frames.
    track = max(second["objects"], key=lambda o: o["confidence"])
    assert track["track_id"] == person["track_id"] is not None
    assert track["track_height_m"] == pytest.approx(1.75, rel=0.05)


def test_latest_frame_wins_and_drops_are_counted(slow_url: str, frame_jpeg: bytes) -> None:
    sent = 9
    with _ws(slow_url) as ws:
        for _ in range(sent - 1):
            ws.send(frame_jpeg)
        ws.send(json.dumps({"seq": 100}))
        ws.send(frame_jpeg)
        results = [_recv(ws)]
        while results[-1]["seq"] != 100:
            results.append(_recv(ws))
        with httpx.Client(base_url=slow_url) as http:
            metrics = http.get("/metrics").text
            camera = http.get("/cameras/scene").json()
    seqs = [r["seq"] for r in results]
    dropped = results[-1]["dropped"]
    assert seqs[0] == 1 and seqs[-1] == 100
    assert seqs == sorted(seqs)
    assert len(results) + dropped == sent  # nothing lost silently, nothing queued
    assert dropped >= sent - 3
    assert f'mohe_frames_dropped_total{{camera="scene"}} {float(dropped)}' in metrics
    assert camera["frames_dropped"] == dropped


def test_undecodable_frame_gets_an_error_and_the_stream_goes_on(url: str,
                                                                frame_jpeg: bytes) -> None:
    with _ws(url) as ws:
        ws.send(b"definitely not an image")
        bad = _recv(ws)
        ws.send(frame_jpeg)
        good = _recv(ws)
    assert bad["seq"] == 1 and bad["error"]["error"] == "not_an_image"
    assert good["seq"] == 2 and good["objects"]


def test_first_text_message_sets_options(url: str, frame_jpeg: bytes) -> None:
    with _ws(url) as ws:
        ws.send(json.dumps({"classes": ["car"], "method": "mohe"}))
        ws.send(frame_jpeg)
        result = _recv(ws)
    assert result["objects"] == [] and result["method"] == "mohe"


@pytest.mark.parametrize(
    "message,code",
    [
        ("this is not json", 1007),
        ("[1, 2, 3]", 1003),
        (json.dumps({"colour": "red"}), 1007),
        (json.dumps({"conf": 7}), 1007),
        (b"\xff\xd8" + bytes(600 * 1024), 1009),
    ],
)
def test_protocol_violations_close_with_a_reason(url: str, message: str | bytes,
                                                 code: int) -> None:
    with _ws(url) as ws:
        ws.send(message)
        with pytest.raises(ConnectionClosed) as info:
            _recv(ws, timeout=10)
    assert info.value.rcvd is not None
    assert info.value.rcvd.code == code
    assert info.value.rcvd.reason
    with httpx.Client(base_url=url) as http:
        assert http.get("/healthz").status_code == 200


def test_unknown_camera_is_refused(url: str) -> None:
    with _ws(url, "camera=nope") as ws, pytest.raises(ConnectionClosed) as info:
        _recv(ws, timeout=10)
    assert info.value.rcvd is not None and info.value.rcvd.code == 4404
    assert "nope" in info.value.rcvd.reason


def _streams(http: httpx.Client) -> str:
    return next(line for line in http.get("/metrics").text.splitlines()
                if line.startswith("mohe_active_streams "))


def test_active_streams_gauge(url: str, frame_jpeg: bytes) -> None:
    with httpx.Client(base_url=url) as http:
        # The server is shared: the streams of the tests before have all ended.
        _until(lambda: _streams(http) == "mohe_active_streams 0.0", "streams left open")
        with _ws(url) as ws:
            ws.send(frame_jpeg)
            _recv(ws)
            assert "mohe_active_streams 1.0" in http.get("/metrics").text
        deadline = time.monotonic() + 5
        while "mohe_active_streams 0.0" not in http.get("/metrics").text:
            assert time.monotonic() < deadline
            time.sleep(0.05)


def _slow_reader(base: str, frame: bytes, runs: Callable[[], int], *, ack: bool,
                 sent: int = 10) -> list[int]:
    """A reader that reads one result while the producer sends ``sent`` frames, each after
    the server has taken the one before (when it takes any), then reads (and acks) once
    more: the seqs of its two results."""
    with _ws(base) as ws:
        ws.send(json.dumps({"input_mode": "fixed", "wait_for_ack": ack}))
        before = runs()
        for n in range(1, sent + 1):
            ws.send(frame)
            if not ack or n == 1:  # with acks the server waits, and takes no other frame
                def taken(count: int = before + n) -> bool:
                    return runs() == count

                _until(taken, f"frame {n} was never processed")
        first = _recv(ws)
        if ack:
            # The ack follows every frame on the socket: the server has the newest already.
            ws.send(json.dumps({"ack": first["seq"]}))
        second = _recv(ws)
    return [first["seq"], second["seq"]]


def test_wait_for_ack_keeps_a_slow_readers_results_fresh(
    app_for: Callable[..., FastAPI], detector: Detector, frame_jpeg: bytes
) -> None:
    counted = StandInDetector(detector)
    small = encode(cv2.resize(cv2.imdecode(np.frombuffer(frame_jpeg, np.uint8), 1), (320, 180)))
    with live_server(app_for(loader=lambda path, settings: counted)) as base:
        queued = _slow_reader(base, small, lambda: counted.runs, ack=False)
        acked = _slow_reader(base, small, lambda: counted.runs, ack=True)
    # Without acks every result waits in the socket: the reader's next result is the one
    # after the first, nine frames behind the newest.
    assert queued == [1, 2]
    # With acks the frames sent meanwhile replace each other: the result after the ack is
    # of the newest frame.
    assert acked == [1, 10]


def test_vertical_on_a_homography_camera_closes_1007_naming_the_ground(url: str) -> None:
    with _ws(url, "camera=mohe-paper-00") as ws:
        ws.send(json.dumps({"method": "vertical"}))
        with pytest.raises(ConnectionClosed) as info:
            ws.recv(timeout=10)
    assert info.value.rcvd is not None and info.value.rcvd.code == 1007
    assert "homography" in info.value.rcvd.reason and "auto, mohe" in info.value.rcvd.reason


@pytest.mark.parametrize(
    ("message", "field"),
    [({"conf": "0.5"}, "conf"), ({"conf": True}, "conf"), ({"seq": 1.5}, "seq"),
     ({"classes": 3}, "classes"), ({"wait_for_ack": "yes"}, "wait_for_ack")],
)
def test_option_types_are_strict(url: str, message: dict[str, Any], field: str) -> None:
    with _ws(url) as ws:
        ws.send(json.dumps(message))
        with pytest.raises(ConnectionClosed) as info:
            ws.recv(timeout=10)
    assert info.value.rcvd is not None and info.value.rcvd.code == 1007
    assert info.value.rcvd.reason.startswith(f"{field}:")

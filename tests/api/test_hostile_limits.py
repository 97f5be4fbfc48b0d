"""Hostile clients that try to kill, stall or fool the server, against a real
uvicorn on loopback configured as `mohe serve` configures it.

Each test takes a class of attack, not one input: any frame whose detector work exceeds the
budget, any EXIF orientation, any slow or oversized header, any stream over a limit. After
each, the server must still answer /healthz and measure a valid frame.
"""

from __future__ import annotations

import contextlib
import json
import logging
import select
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import numpy.typing as npt
import pytest
from hostile import (
    bmp_core,
    jpeg_with_orientation,
    json_reply,
    png_claiming,
    png_with_orientation,
    raw_connect,
    read_reply,
)
from scenes import encode, render_person, scene_profile
from support import connections_from, live_server, make_settings, open_raw_stream, wait_until
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import ClientConnection, connect

from app.api.app import create_app
from app.camera.profile import CameraProfile
from app.camera.store import save_profile
from app.core.config import Settings
from app.detection.detector import Detector

#: Small limits, so every one of them is cheap to reach from a test.
LIMITS: dict[str, Any] = {
    "max_work_mpx": 2.0, "header_timeout_s": 1.0, "body_timeout_s": 1.5, "max_header_kb": 8,
    "max_connections": 40, "max_connections_per_client": 20,
    "max_streams": 3, "max_streams_per_client": 2,
    "stream_max_text_kb": 4, "stream_idle_timeout_s": 3.0, "max_objects": 20,
    "max_result_header_kb": 2.0, "max_upload_mb": 2.0, "stream_max_message_mb": 2.0,
}


def panorama_profile() -> CameraProfile:
    """A 16:1 camera: wide frames that tiles mode cuts into one long row of tiles."""
    return CameraProfile.model_validate({
        "id": "pano", "image_size": [6400, 400],
        "intrinsics": {"fx": 1000.0, "fy": 1000.0, "cx": 3200.0, "cy": 200.0},
        "distortion": {"model": "none", "coefficients": []},
        "ground": {"mount": {"height_m": 1.5, "pitch_deg": 4.0, "roll_deg": 0.0}},
    })


class WorkLog:
    """Records the size of every batch the real ONNX session runs (model-input pixels)."""

    def __init__(self, detector: Detector) -> None:
        self.runs: list[int] = []
        self._lock = threading.Lock()
        plain_run = detector._run

        def counted(
            tensor: npt.NDArray[np.float32], session: object = None
        ) -> list[npt.NDArray[np.float32]]:
            with self._lock:
                self.runs.append(int(tensor.shape[0] * tensor.shape[2] * tensor.shape[3]))
            return plain_run(tensor, session)

        detector._run = counted  # type: ignore[method-assign]


@pytest.fixture(scope="module")
def counted_detector(nanodet_path: Path) -> tuple[Detector, WorkLog]:
    """A detector of its own (its session runs are recorded), not the shared one; on one
    intra-op thread like the shared one."""
    detector = Detector.from_path(nanodet_path, intra_op_threads=1)
    return detector, WorkLog(detector)


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path: Path = tmp_path_factory.mktemp("calibrations")
    save_profile(scene_profile(), path / "scene.json")
    save_profile(panorama_profile(), path / "pano.json")
    return path


@pytest.fixture(scope="module")
def settings(folder: Path) -> Settings:
    return make_settings(folder, **LIMITS)


@pytest.fixture(scope="module")
def server(settings: Settings, counted_detector: tuple[Detector, WorkLog]) -> Iterator[str]:
    detector, _ = counted_detector
    app = create_app(settings, loader=lambda spec, s: detector)
    with live_server(app, settings, log_level="info") as url:
        yield url


@pytest.fixture
def http(server: str) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server, timeout=30) as client:
        yield client


@pytest.fixture(scope="module")
def valid_jpeg() -> bytes:
    """A 640×360 frame of the scene camera with a 1.75 m person 7 m ahead."""
    frame = render_person(scene_profile(), distance_m=7.0, height_m=1.75)
    return encode(np.ascontiguousarray(cv2.resize(frame, (640, 360), interpolation=cv2.INTER_AREA)))


def still_serving(http: httpx.Client, valid_jpeg: bytes) -> None:
    """Liveness answers and a valid frame is measured."""
    assert http.get("/healthz").json() == {"status": "ok"}
    r = http.post("/estimate", content=valid_jpeg, headers={"Content-Type": "image/jpeg"})
    assert r.status_code == 200, r.text
    assert any(o["label"] == "person" for o in r.json()["objects"])


def refusals(http: httpx.Client, limit: str) -> float:
    """mohe_limit_refusals_total{limit=...} as /metrics reports it."""
    for line in http.get("/metrics").text.splitlines():
        if line.startswith(f'mohe_limit_refusals_total{{limit="{limit}"}}'):
            return float(line.split()[-1])
    return 0.0


# --- work budget: tiles × pixels, from the header ---------------------------------------------

def blank_png(width: int, height: int) -> bytes:
    """A real, decodable all-black PNG (compresses to almost nothing at any size)."""
    return encode(np.zeros((height, width, 3), np.uint8), ".png")


#: (camera, width, height, input mode): frames of each camera's aspect in every mode, and
#: frames with no camera's aspect (the red team's 240000×40 and 20000×40).
WORK_CASES = [
    ("scene", 1280, 720, "native"), ("scene", 1920, 1080, "native"),
    ("scene", 2560, 1440, "tiles"), ("scene", 3840, 2160, "fixed"),
    ("scene", 7680, 4320, "native"), ("scene", 9424, 5301, "native"),
    ("pano", 3200, 200, "tiles"), ("pano", 6400, 400, "tiles"), ("pano", 12800, 800, "tiles"),
    ("pano", 3200, 200, "native"), ("pano", 6400, 400, "native"),
    ("scene", 240_000, 40, "tiles"), ("scene", 20_000, 40, "tiles"),
    ("pano", 240_000, 40, "tiles"),
]


@pytest.mark.parametrize("camera,width,height,mode", WORK_CASES,
                         ids=[f"{c}-{w}x{h}-{m}" for c, w, h, m in WORK_CASES])
def test_no_frame_makes_the_detector_work_past_the_budget(
    camera: str, width: int, height: int, mode: str, http: httpx.Client,
    counted_detector: tuple[Detector, WorkLog], valid_jpeg: bytes,
) -> None:
    _, work = counted_detector
    budget = LIMITS["max_work_mpx"] * 1e6
    # Frames that pass go in real (so the detector really runs them); frames that should not
    # pass need not be decodable: they must be refused from their header alone.
    small = width * height <= 9_000_000
    data = blank_png(width, height) if small else png_claiming(width, height)
    before = len(work.runs)
    start = time.perf_counter()
    r = http.post("/estimate", params={"camera": camera, "input_mode": mode}, content=data,
                  headers={"Content-Type": "image/png"})
    elapsed = time.perf_counter() - start
    runs = work.runs[before:]
    if r.status_code == 200:
        assert runs and max(runs) <= budget  # what the session really ran, not the plan
    else:
        assert r.status_code in (413, 422), r.text
        assert r.json()["error"] in ("over_work_budget", "invalid_option"), r.text
        assert runs == [] and elapsed < 2.0  # refused before any detector work
    still_serving(http, valid_jpeg)


def test_the_red_team_crash_frame_is_refused_at_once(
    http: httpx.Client, counted_detector: tuple[Detector, WorkLog], valid_jpeg: bytes
) -> None:
    # 240000×40, 9.6 MP: its tiles once took the server to 12 GB and a SIGKILL.
    _, work = counted_detector
    data = blank_png(240_000, 40)
    assert len(data) < 100_000
    before = len(work.runs)
    start = time.perf_counter()
    r = http.post("/estimate", content=data, headers={"Content-Type": "image/png"})
    assert r.status_code == 422 and "aspect ratio" in r.json()["detail"]
    assert time.perf_counter() - start < 1.0 and len(work.runs) == before
    still_serving(http, valid_jpeg)


def test_budget_refusal_names_the_work_and_the_setting(http: httpx.Client) -> None:
    r = http.post("/estimate", params={"camera": "pano", "input_mode": "tiles"},
                  content=png_claiming(12_800, 800), headers={"Content-Type": "image/png"})
    assert r.status_code == 413
    body = r.json()
    assert body["error"] == "over_work_budget"
    assert "MOHE_MAX_WORK_MPX" in body["detail"] and "12800×800" in body["detail"]
    assert refusals(http, "over_work_budget") >= 1


# --- EXIF orientation: never a changed height ---------------------------------------------------

def test_any_exif_orientation_is_refused_with_a_clear_422(
    http: httpx.Client, valid_jpeg: bytes
) -> None:
    png = encode(cv2.imdecode(np.frombuffer(valid_jpeg, np.uint8), cv2.IMREAD_COLOR), ".png")
    for orientation in range(2, 9):
        for data, kind in ((jpeg_with_orientation(valid_jpeg, orientation), "image/jpeg"),
                           (png_with_orientation(png, orientation), "image/png")):
            r = http.post("/estimate", content=data, headers={"Content-Type": kind})
            assert r.status_code == 422, (orientation, kind, r.text)
            body = r.json()
            assert body["error"] == "exif_orientation"
            assert f"orientation {orientation}" in body["detail"]
            assert "sensor" in body["detail"]
    # Orientation 1 means "as stored": measured like a frame without a tag.
    plain = http.post("/estimate", content=valid_jpeg, headers={"Content-Type": "image/jpeg"})
    tagged = http.post("/estimate", content=jpeg_with_orientation(valid_jpeg, 1),
                       headers={"Content-Type": "image/jpeg"})
    assert tagged.status_code == 200
    assert tagged.json()["objects"] == plain.json()["objects"]


def test_sensor_mode_measures_every_orientation_as_stored(
    folder: Path, counted_detector: tuple[Detector, WorkLog], valid_jpeg: bytes
) -> None:
    detector, _ = counted_detector
    settings = make_settings(folder, exif_orientation="sensor")
    app = create_app(settings, loader=lambda spec, s: detector)
    with live_server(app, settings) as url, httpx.Client(base_url=url, timeout=30) as client:
        plain = client.post("/estimate", content=valid_jpeg,
                            headers={"Content-Type": "image/jpeg"}).json()
        person = [o["height_m"] for o in plain["objects"] if o["label"] == "person"]
        assert person and abs(person[0] - 1.75) < 0.2
        for orientation in range(1, 9):
            r = client.post("/estimate", content=jpeg_with_orientation(valid_jpeg, orientation),
                            headers={"Content-Type": "image/jpeg"})
            assert r.status_code == 200, r.text
            # The same pixels, the same heights: metadata never changes a height.
            assert r.json()["frame"] == plain["frame"]
            assert [o["height_m"] for o in r.json()["objects"]] == [
                o["height_m"] for o in plain["objects"]
            ]


# --- expensive but legal: conf=0, objects and the result header ---------------------------------

def test_conf_zero_is_bounded_in_time_objects_and_header(
    http: httpx.Client, valid_jpeg: bytes
) -> None:
    start = time.perf_counter()
    r = http.post("/estimate", params={"conf": 0, "classes": "person,car,dog,chair"},
                  content=valid_jpeg, headers={"Content-Type": "image/jpeg"})
    assert r.status_code == 200
    assert len(r.json()["objects"]) <= LIMITS["max_objects"]
    assert time.perf_counter() - start < 10.0
    annotated = http.post("/estimate", params={"conf": 0, "annotate": 1}, content=valid_jpeg,
                          headers={"Content-Type": "image/jpeg"})
    assert annotated.status_code == 200
    header = annotated.headers["X-Mohe-Result"]
    assert len(header) <= LIMITS["max_result_header_kb"] * 1024
    result = json.loads(header)
    assert result["objects_omitted"] > 0  # said, not silently cut
    assert refusals(http, "result_header") >= 1 and refusals(http, "objects") >= 1
    still_serving(http, valid_jpeg)


# --- slow and oversized requests at the socket ---------------------------------------------------

@pytest.mark.parametrize("sent,limit", [
    (b"", "header_timeout"),
    (b"GET /healthz HTTP/1.1\r\nHost: x\r\n", "header_timeout"),
    (b"POST /estimate HTTP/1.1\r\nHost: x\r\nContent-Type: image/jpeg\r\n"
     b"Content-Length: 5000\r\n\r\n\xff\xd8\xff", "body_timeout"),
], ids=["silent", "headers never finished", "body never finished"])
def test_slow_clients_get_408_in_time(
    sent: bytes, limit: str, server: str, http: httpx.Client, valid_jpeg: bytes
) -> None:
    before = refusals(http, limit)
    with raw_connect(server) as sock:
        start = time.perf_counter()
        sock.sendall(sent)
        status, body = json_reply(sock, timeout_s=10)
        elapsed = time.perf_counter() - start
    assert status == 408 and body["error"] == "request_timeout"
    wanted = LIMITS["header_timeout_s" if limit == "header_timeout" else "body_timeout_s"]
    assert wanted * 0.8 <= elapsed < wanted + 3
    assert refusals(http, limit) == before + 1
    still_serving(http, valid_jpeg)


def test_keep_alive_does_not_reset_the_header_clock(
    server: str, http: httpx.Client, valid_jpeg: bytes
) -> None:
    with raw_connect(server) as sock:
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        assert read_reply(sock)[0] == 200
        sock.sendall(b"GET /healthz HTTP/1.1\r\n")  # a second request, left unfinished
        start = time.perf_counter()
        for _ in range(3):  # a header byte now and then: still not a finished header
            time.sleep(0.3)
            sock.sendall(b"X")
        status, _ = json_reply(sock)
    assert status == 408 and time.perf_counter() - start < 3.5
    still_serving(http, valid_jpeg)


@pytest.mark.parametrize("head,status,code", [
    (b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * 65_536 + b"\r\n\r\n", 431,
     "header_too_large"),
    (b"GET /healthz HTTP/1.1\r\nHost: x\r\n" + b"X-Many: b\r\n" * 2000 + b"\r\n", 431,
     "header_too_large"),
    (b"GET /" + b"a" * 20_000 + b" HTTP/1.1\r\nHost: x\r\n\r\n", 414, "uri_too_long"),
    (b"GET /\x01\xff HTTP/1.1\r\nHost: x\r\n\r\n", 400, "bad_request"),
    (b"GET /healthz HTTP/1.1\r\nHost: x\r\nBad Header\r\n\r\n", 400, "bad_request"),
    (b"NOT-HTTP\r\n\r\n", 400, "bad_request"),
    (b"GET /stream HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\r\n",
     400, "bad_request"),
    (b"GET /stream HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
     b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 7\r\n\r\n",
     400, "bad_request"),
], ids=["one 64 KB header", "2000 headers", "20 KB URL", "bad bytes in the path",
        "header without colon", "not HTTP", "WS upgrade without key", "WS version 7"])
def test_errors_uvicorn_answers_itself_are_json(
    head: bytes, status: int, code: str, server: str, http: httpx.Client, valid_jpeg: bytes
) -> None:
    with raw_connect(server) as sock:
        sock.sendall(head)
        got, body = json_reply(sock)
    assert got == status and body["error"] == code, body
    still_serving(http, valid_jpeg)


def _eventually_serving(http: httpx.Client, valid_jpeg: bytes) -> None:
    deadline = time.monotonic() + 5
    while True:
        try:
            still_serving(http, valid_jpeg)
            return
        except (AssertionError, httpx.HTTPError):
            assert time.monotonic() < deadline
            time.sleep(0.1)


def test_connections_per_address_are_limited_and_released(
    server: str, http: httpx.Client, valid_jpeg: bytes
) -> None:
    per_client = LIMITS["max_connections_per_client"]
    idle = [raw_connect(server, source="127.0.0.9") for _ in range(per_client)]
    try:
        wait_until(lambda: connections_from(server, "127.0.0.9") == per_client,
                   "the server never took the idle connections", timeout_s=10)
        with raw_connect(server, source="127.0.0.9") as extra:
            status, body = json_reply(extra)
        assert status == 429 and "MOHE_MAX_CONNECTIONS_PER_CLIENT" in body["detail"]
        still_serving(http, valid_jpeg)  # another address is not affected
    finally:
        for sock in idle:
            sock.close()
    wait_until(lambda: connections_from(server, "127.0.0.9") == 0,
               "the closed connections were never released", timeout_s=10)
    with raw_connect(server, source="127.0.0.9") as again:  # released on close
        again.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        assert read_reply(again)[0] == 200
    assert refusals(http, "connections_per_client") >= 1


def test_connections_over_the_limit_are_refused_and_released(
    server: str, http: httpx.Client, valid_jpeg: bytes
) -> None:
    # One connection per address, so only the overall limit applies.
    idle = [raw_connect(server, source=f"127.0.1.{k + 1}")
            for k in range(LIMITS["max_connections"] + 1)]
    try:
        # The first answer any of them gets: the refusal, sent on accepting the one too many
        # (the others are answered only by their header timeout, later).
        answered, _, _ = select.select(idle, [], [], 10)
        assert answered, "no connection was refused"
        status, body = json_reply(answered[0])
        assert status == 503 and "MOHE_MAX_CONNECTIONS" in body["detail"]
    finally:
        for sock in idle:
            sock.close()
    _eventually_serving(http, valid_jpeg)  # the idle ones are gone: the next client is served
    assert refusals(http, "connections") >= 1


# --- WebSocket admission and limits --------------------------------------------------------------

def _ws(server: str, source: str = "127.0.0.1") -> ClientConnection:
    """A /stream connection from ``source`` (any 127.x address reaches the loopback server)."""
    parsed = httpx.URL(server)
    sock = socket.create_connection((parsed.host, parsed.port), timeout=10,
                                    source_address=(source, 0))
    return connect(server.replace("http://", "ws://") + "/stream?camera=scene", sock=sock,
                   open_timeout=10)


def _ws_once_free(server: str, timeout_s: float = 10.0) -> ClientConnection:
    """A /stream connection as soon as the server has a slot for it: the slots of sockets
    just closed come back once the server has seen them close."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return _ws(server)
        except InvalidStatus as refused:
            assert refused.response.status_code in (429, 503)
            assert time.monotonic() < deadline, "the closed streams' slots never came back"
            time.sleep(0.02)


def test_streams_per_client_and_overall_are_limited_at_the_handshake(
    server: str, http: httpx.Client, valid_jpeg: bytes
) -> None:
    per_client = LIMITS["max_streams_per_client"]
    with contextlib.ExitStack() as held:
        for _ in range(per_client):
            held.enter_context(_ws(server))
        with pytest.raises(InvalidStatus) as info:
            held.enter_context(_ws(server))
        assert info.value.response.status_code == 429
        assert json.loads(info.value.response.body)["error"] == "too_many_streams_per_client"
        # Another address may still open one, until the overall limit.
        held.enter_context(_ws(server, "127.0.0.2"))
        with pytest.raises(InvalidStatus) as info:
            held.enter_context(_ws(server, "127.0.0.3"))
        assert info.value.response.status_code == 503
        assert "MOHE_MAX_STREAMS" in json.loads(info.value.response.body)["detail"]
    with _ws_once_free(server) as ws:  # slots are given back on close
        ws.send(valid_jpeg)
        assert "objects" in json.loads(ws.recv(timeout=30))
    assert refusals(http, "streams_per_client") >= 1 and refusals(http, "streams") >= 1


def _closed(ws: ClientConnection, timeout_s: float = 20) -> tuple[int, str]:
    with pytest.raises(ConnectionClosed) as info:
        while True:
            ws.recv(timeout=timeout_s)
    assert info.value.rcvd is not None, "no close frame"
    return info.value.rcvd.code, info.value.rcvd.reason


def test_oversized_text_message_closes_before_it_is_parsed(
    server: str, http: httpx.Client, valid_jpeg: bytes
) -> None:
    # A 1 MB JSON options message once stalled the event loop while parsed (8 s /healthz).
    huge = json.dumps({"classes": ["person"] * 150_000})
    before = refusals(http, "stream_text_size")
    with _ws(server) as ws:
        try:
            ws.send(huge)
        except (OSError, ConnectionClosed):
            # The server closes at the frame's header, so on a busy machine the rest of
            # the 1.5 MB can meet a closed socket (EPIPE) and the close frame goes with the
            # reset; the refusal counter below still says why.
            pass
        else:
            code, reason = _closed(ws)
            assert code == 1009 and "MOHE_STREAM_MAX_TEXT_KB" in reason
    assert refusals(http, "stream_text_size") == before + 1
    still_serving(http, valid_jpeg)


def test_a_huge_text_frame_is_closed_at_its_header(
    server: str, http: httpx.Client, valid_jpeg: bytes
) -> None:
    # A 1 MB text frame announced (under the server's largest message, so the websockets
    # parser would buffer it whole first: two clients sending 19 MB ones to the default
    # server held 500 MiB), 64 KB of it sent: the close comes before the rest.
    before = refusals(http, "stream_text_size")
    with open_raw_stream(server) as sock:
        header = bytes([0x81, 0x80 | 127]) + (1 << 20).to_bytes(8, "big") + b"\x00" * 4
        sock.sendall(header + b" " * (64 << 10))
        start = time.perf_counter()
        sock.settimeout(5)
        close = sock.recv(256)
    assert close[0] == 0x88, close  # a close frame, not more waiting for the payload
    assert int.from_bytes(close[2:4], "big") == 1009
    assert b"MOHE_STREAM_MAX_TEXT_KB" in close
    assert time.perf_counter() - start < 5
    assert refusals(http, "stream_text_size") == before + 1
    still_serving(http, valid_jpeg)


def test_streams_refuse_compression(server: str) -> None:
    # A deflated text message would announce its compressed size at the frame header.
    with _ws(server) as ws:
        assert ws.response is not None
        assert "Sec-WebSocket-Extensions" not in ws.response.headers
        assert ws.request is not None
        assert "permessage-deflate" in ws.request.headers["Sec-WebSocket-Extensions"]


def test_a_silent_stream_is_closed_after_the_idle_timeout(
    server: str, http: httpx.Client, valid_jpeg: bytes
) -> None:
    with _ws(server) as ws:
        start = time.perf_counter()
        code, reason = _closed(ws)
    assert code == 4408 and "MOHE_STREAM_IDLE_TIMEOUT_S" in reason
    assert LIMITS["stream_idle_timeout_s"] * 0.8 <= time.perf_counter() - start < 10
    still_serving(http, valid_jpeg)


def test_healthz_stays_fast_while_streams_flood_text(
    server: str, http: httpx.Client, valid_jpeg: bytes
) -> None:
    stop = threading.Event()
    huge = json.dumps({"classes": ["person"] * 200_000})

    def flood(source: str) -> None:
        while not stop.is_set():
            try:
                with _ws(server, source) as ws:
                    ws.send(huge)
                    ws.recv(timeout=5)
            except (ConnectionClosed, InvalidStatus, OSError, TimeoutError):
                pass

    threads = [threading.Thread(target=flood, args=(f"127.0.0.{k}",)) for k in (5, 6)]
    flooded = refusals(http, "stream_text_size")
    for t in threads:
        t.start()
    try:
        wait_until(lambda: refusals(http, "stream_text_size") >= flooded + 2,
                   "the flood never reached the server", timeout_s=20)
        latencies = []
        for _ in range(20):
            start = time.perf_counter()
            assert http.get("/healthz").status_code == 200
            latencies.append(time.perf_counter() - start)
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=15)
    assert float(np.median(latencies)) < 0.5
    still_serving(http, valid_jpeg)


def test_websocket_log_lines_carry_no_query_string(server: str) -> None:
    records: list[str] = []

    class Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            records.append(record.getMessage())

    handler = Keep()
    logger = logging.getLogger("uvicorn.error")
    level = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)  # another live server may have set it to warning
    try:
        url = server.replace("http://", "ws://") + "/stream?camera=scene&token=SECRET%0Aforged"
        # uvicorn logs the handshake's line before it sends the answer that `connect` waits
        # for: the line is in by the time the socket is open.
        with connect(url, open_timeout=10) as ws:
            ws.close()
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)
    lines = [r for r in records if "WebSocket" in r]
    assert lines and all("/stream" in r for r in lines)
    assert not any("SECRET" in r or "camera=" in r for r in records)


# --- small defects ------------------------------------------------------------------------------

def test_405_names_the_allowed_methods(http: httpx.Client) -> None:
    r = http.get("/estimate")
    assert r.status_code == 405 and r.headers["Allow"] == "POST"
    assert r.json()["error"] == "method_not_allowed"


@pytest.mark.parametrize("path", ["/healthz", "/readyz", "/cameras", "/cameras/scene"])
def test_head_is_answered_like_get_without_a_body(path: str, http: httpx.Client) -> None:
    head = http.head(path)
    get = http.get(path)
    assert head.status_code == get.status_code == 200
    assert head.content == b""
    assert head.headers["content-type"] == get.headers["content-type"]


def test_os2_bmp_is_decoded(http: httpx.Client, valid_jpeg: bytes) -> None:
    frame = cv2.imdecode(np.frombuffer(valid_jpeg, np.uint8), cv2.IMREAD_COLOR)
    r = http.post("/estimate", content=bmp_core(frame), headers={"Content-Type": "image/bmp"})
    assert r.status_code == 200, r.text
    assert r.json()["frame"] == {"width": 640, "height": 360}
    assert any(o["label"] == "person" for o in r.json()["objects"])


def test_open_routes_show_no_host_paths(http: httpx.Client, folder: Path) -> None:
    models = http.get("/readyz").json()["models"]
    assert models == ["nanodet-m"]
    text = http.get("/cameras").text
    assert str(folder) not in text and "/work" not in text and "/tmp" not in text

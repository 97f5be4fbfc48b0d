"""Hostile inputs to /estimate and /stream, against a real uvicorn on loopback.

Every case must get the right 4xx status (or WebSocket close code) with a JSON error body,
and afterwards the service must still answer /healthz and serve the next valid request.
"""

from __future__ import annotations

import base64
import json
import re
import socket
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
from hostile import bmp_claiming, jpeg_claiming, png_claiming, webp_claiming
from scenes import encode, render_person, scene_profile
from support import live_server, make_settings
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from app.api.app import create_app
from app.camera.store import save_profile
from app.detection.detector import Detector

#: Small limits so "over the limit" is cheap to send; the valid frame stays well under them.
UPLOAD_MB = 0.25
UPLOAD_LIMIT = int(UPLOAD_MB * 1024 * 1024)
WS_MB = 0.25


def _noise(width: int, height: int) -> np.ndarray:
    rng = np.random.default_rng(3)
    return cv2.GaussianBlur(rng.integers(0, 255, (height, width, 3), dtype=np.uint8), (5, 5), 0)


NOISE_JPEG = encode(_noise(320, 180))
NOISE_PNG = encode(_noise(320, 180), ".png")


def multipart(boundary: str, parts: list[tuple[str, str, bytes]]) -> bytes:
    """A multipart/form-data body: parts are (field name, content type, bytes)."""
    out = b""
    for name, ctype, data in parts:
        out += (
            f"--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"; "
            f"filename=\"x\"\r\nContent-Type: {ctype}\r\n\r\n"
        ).encode() + data + b"\r\n"
    return out + f"--{boundary}--\r\n".encode()


# --- fixtures --------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def valid_jpeg() -> bytes:
    """A 640×360 frame of the scene camera (same aspect) with a person 7 m ahead."""
    frame = render_person(scene_profile(), distance_m=7.0, height_m=1.75)
    small = cv2.resize(frame, (640, 360), interpolation=cv2.INTER_AREA)
    data: bytes = encode(np.ascontiguousarray(small, dtype=np.uint8))
    return data


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory, detector: Detector) -> Iterator[str]:
    """One uvicorn for the whole corpus: the scene camera, small upload and message limits."""
    folder: Path = tmp_path_factory.mktemp("calibrations")
    save_profile(scene_profile(), folder / "scene.json")
    settings = make_settings(folder, max_upload_mb=UPLOAD_MB, stream_max_message_mb=WS_MB)
    app = create_app(settings, loader=lambda path, s: detector)
    with live_server(app) as url:
        yield url


@pytest.fixture
def http(server: str) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server, timeout=30) as c:
        yield c


def assert_still_serving(http: httpx.Client, valid_jpeg: bytes) -> None:
    """The service survived: liveness answers and a valid frame is measured."""
    assert http.get("/healthz").json() == {"status": "ok"}
    r = http.post("/estimate", content=valid_jpeg, headers={"Content-Type": "image/jpeg"})
    assert r.status_code == 200, r.text
    assert any(o["label"] == "person" for o in r.json()["objects"])


def assert_json_error(r: httpx.Response, status: int, code: str | None) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/json")
    body: dict[str, Any] = r.json()
    assert set(body) == {"error", "detail"} and body["detail"], body
    if code is not None:
        assert body["error"] == code, body
    return body


# --- /estimate: one table of cases -----------------------------------------------------------

@dataclass(frozen=True)
class Case:
    """One hostile request and the answer it must get."""

    status: int
    code: str | None
    body: bytes = b""
    content_type: str | None = "image/jpeg"
    query: dict[str, Any] = field(default_factory=dict)
    method: str = "POST"
    path: str = "/estimate"


_B = "x-mohe-boundary"
_MP = f"multipart/form-data; boundary={_B}"

CASES: dict[str, Case] = {
    "empty body": Case(400, "empty_body"),
    "empty body, no content type": Case(400, "empty_body", content_type=None),
    "text, not an image": Case(400, "not_an_image", b"hello, I am not a picture",
                               "application/octet-stream"),
    "random bytes as jpeg": Case(400, "not_an_image", bytes(range(256)) * 8),
    "gif bytes as png": Case(400, "not_an_image", b"GIF89a\x01\x00\x01\x00\x00\x00\x00;",
                             "image/png"),
    "truncated jpeg": Case(400, "invalid_image", NOISE_JPEG[: len(NOISE_JPEG) // 2]),
    "truncated png": Case(400, "invalid_image", NOISE_PNG[: len(NOISE_PNG) // 2], "image/png"),
    "jpeg magic then garbage": Case(400, "invalid_image", b"\xff\xd8\xff" + b"\x17" * 200),
    "png signature only": Case(400, "invalid_image", b"\x89PNG\r\n\x1a\n", "image/png"),
    "zero-sized png header": Case(400, "invalid_image", png_claiming(0, 720), "image/png"),
    "png bomb 100000x100000": Case(413, "too_many_pixels", png_claiming(100_000, 100_000),
                                   "image/png"),
    "jpeg bomb 65000x65000": Case(413, "too_many_pixels", jpeg_claiming(65_000, 65_000)),
    "bmp bomb 30000x30000": Case(413, "too_many_pixels", bmp_claiming(30_000, 30_000),
                                 "image/bmp"),
    "webp bomb 16384x16384": Case(413, "too_many_pixels", webp_claiming(16_384, 16_384),
                                  "image/webp"),
    "wrong aspect ratio": Case(422, "invalid_option", encode(_noise(200, 200))),
    "over the upload limit (declared)": Case(413, "payload_too_large",
                                             b"\xff\xd8\xff" + b"\0" * UPLOAD_LIMIT),
    "content type text/plain": Case(415, "unsupported_media_type", NOISE_JPEG, "text/plain"),
    "content type image/gif": Case(415, "unsupported_media_type", NOISE_JPEG, "image/gif"),
    "content type garbage": Case(415, "unsupported_media_type", NOISE_JPEG, "image/../../x;;"),
    "multipart without boundary": Case(400, "bad_multipart", b"--x\r\n\r\n", "multipart/form-data"),
    "multipart garbage": Case(400, "bad_multipart", b"this is not multipart at all", _MP),
    "multipart without file field": Case(
        400, "bad_multipart", multipart(_B, [("photo", "image/jpeg", NOISE_JPEG)]), _MP),
    "multipart file as text/plain": Case(
        415, "unsupported_media_type", multipart(_B, [("file", "text/plain", NOISE_JPEG)]), _MP),
    "multipart file not an image": Case(
        400, "not_an_image", multipart(_B, [("file", "image/jpeg", b"nope")]), _MP),
    "invalid json": Case(400, "invalid_json", b'{"image": ', "application/json"),
    "json array": Case(400, "invalid_json", b"[1, 2, 3]", "application/json"),
    "json image not a string": Case(400, "invalid_json", b'{"image": 12}', "application/json"),
    "bad base64": Case(400, "invalid_base64", b'{"image": "@@not base64@@"}', "application/json"),
    "base64 of text": Case(400, "not_an_image",
                           json.dumps({"image": base64.b64encode(b"text").decode()}).encode(),
                           "application/json"),
    "unknown camera": Case(404, "unknown_camera", NOISE_JPEG, query={"camera": "nope"}),
    "camera ../etc/passwd": Case(404, "unknown_camera", NOISE_JPEG,
                                 query={"camera": "../etc/passwd"}),
    "camera ..%2f..%2fetc": Case(404, "unknown_camera", NOISE_JPEG,
                                 query={"camera": "..%2f..%2fcalibrations%2fscene"}),
    "camera id 10 kB long": Case(422, "invalid_option", NOISE_JPEG, query={"camera": "a" * 10_000}),
    "conf negative": Case(422, "invalid_option", NOISE_JPEG, query={"conf": -0.1}),
    "conf over 1": Case(422, "invalid_option", NOISE_JPEG, query={"conf": 1.5}),
    "conf nan": Case(422, "invalid_option", NOISE_JPEG, query={"conf": "nan"}),
    "conf not a number": Case(422, "invalid_option", NOISE_JPEG, query={"conf": "high"}),
    "unknown class": Case(422, "invalid_option", NOISE_JPEG, query={"classes": "unicorn"}),
    "unknown method": Case(422, "invalid_option", NOISE_JPEG, query={"method": "magic"}),
    "unknown input mode": Case(422, "invalid_option", NOISE_JPEG, query={"input_mode": "zoom"}),
    "annotate not a bool": Case(422, "invalid_option", NOISE_JPEG, query={"annotate": "maybe"}),
    "GET /estimate": Case(405, "method_not_allowed", method="GET"),
    "unknown route": Case(404, "not_found", method="GET", path="/etc/passwd"),
    "camera path traversal": Case(404, "not_found", method="GET",
                                  path="/cameras/..%2F..%2Fetc%2Fpasswd"),
    "camera id ..": Case(404, "unknown_camera", method="GET", path="/cameras/%2e%2e"),
}


@pytest.mark.parametrize("name", list(CASES))
def test_hostile_request_gets_a_json_4xx(
    name: str, http: httpx.Client, valid_jpeg: bytes
) -> None:
    case = CASES[name]
    headers = {} if case.content_type is None else {"Content-Type": case.content_type}
    r = http.request(case.method, case.path, params=case.query, content=case.body,
                     headers=headers)
    body = assert_json_error(r, case.status, case.code)
    # Nothing of the filesystem leaks into an answer about a path-like camera id.
    assert "root:" not in body["detail"]
    assert_still_serving(http, valid_jpeg)


# --- uploads at the socket level: streamed over the limit, client gone mid-upload ------------

@pytest.mark.parametrize(
    "data,content_type",
    [(encode(np.zeros((1, 1, 3), np.uint8), ".png"), "image/png"),
     (encode(np.zeros((1, 1, 3), np.uint8)), "image/jpeg"),
     (encode(np.zeros((1, 1, 3), np.uint8), ".bmp"), "image/bmp")],
    ids=["1x1 png", "1x1 jpeg", "1x1 bmp"],
)
def test_tiny_images_are_refused(
    data: bytes, content_type: str, http: httpx.Client, valid_jpeg: bytes
) -> None:
    # A 1×1 image decodes, but holds nothing to measure: 422, named, and nothing breaks.
    r = http.post("/estimate", content=data, headers={"Content-Type": content_type})
    assert r.status_code == 422, r.text
    assert r.json()["error"] == "image_too_small" and "1×1" in r.json()["detail"]
    assert_still_serving(http, valid_jpeg)


def _raw_request(url: str, head: str) -> socket.socket:
    host, port = httpx.URL(url).host, httpx.URL(url).port
    assert port is not None
    sock = socket.create_connection((host, port), timeout=10)
    sock.sendall(head.encode("latin-1"))
    return sock


def _read_response(sock: socket.socket) -> tuple[int, dict[str, Any]]:
    data = b""
    while b"\r\n\r\n" not in data or len(data.split(b"\r\n\r\n", 1)[1]) < 2:
        chunk = sock.recv(65536)
        if not chunk:
            break
        data += chunk
        if b"}" in data.split(b"\r\n\r\n", 1)[-1]:
            break
    head, _, rest = data.partition(b"\r\n\r\n")
    status = int(head.split()[1])
    match = re.search(rb"\{.*\}", rest, re.S)
    assert match, data
    return status, json.loads(match.group(0))


def test_chunked_upload_over_limit_refused_before_it_ends(
    server: str, http: httpx.Client, valid_jpeg: bytes
) -> None:
    sock = _raw_request(
        server,
        "POST /estimate HTTP/1.1\r\nHost: x\r\nContent-Type: image/jpeg\r\n"
        "Transfer-Encoding: chunked\r\n\r\n",
    )
    with sock:
        chunk = b"\xff" * 16_384
        # Just past the limit, and the terminating chunk is never sent: an answer now proves
        # the server stopped reading rather than buffering a body it was never going to get.
        for _ in range(UPLOAD_LIMIT // len(chunk) + 2):
            sock.sendall(f"{len(chunk):x}\r\n".encode() + chunk + b"\r\n")
        status, body = _read_response(sock)
    assert status == 413 and body["error"] == "payload_too_large"
    assert "while streaming" in body["detail"]
    assert_still_serving(http, valid_jpeg)


def test_declared_length_over_limit_refused_without_reading(
    server: str, http: httpx.Client, valid_jpeg: bytes
) -> None:
    sock = _raw_request(
        server,
        "POST /estimate HTTP/1.1\r\nHost: x\r\nContent-Type: image/jpeg\r\n"
        "Content-Length: 10000000000\r\n\r\n",
    )
    with sock:
        status, body = _read_response(sock)
    assert status == 413 and "10000000000 bytes" in body["detail"]
    assert_still_serving(http, valid_jpeg)


def _metric(http: httpx.Client, pattern: str) -> float:
    text = http.get("/metrics").text
    match = re.search(pattern, text, re.M)
    return float(match.group(1)) if match else 0.0


def test_client_gone_mid_upload(server: str, http: httpx.Client, valid_jpeg: bytes) -> None:
    gone = r'^mohe_requests_total\{method="POST",route="/estimate",status="499"\} (\S+)'
    before = _metric(http, gone)
    sock = _raw_request(
        server,
        "POST /estimate HTTP/1.1\r\nHost: x\r\nContent-Type: image/jpeg\r\n"
        "Content-Length: 100000\r\n\r\n",
    )
    sock.sendall(valid_jpeg[:4000])
    sock.close()
    deadline = time.monotonic() + 10
    while _metric(http, gone) <= before:
        assert time.monotonic() < deadline, "the abandoned upload was never counted"
        time.sleep(0.05)
    assert_still_serving(http, valid_jpeg)


# --- /stream ---------------------------------------------------------------------------------

def _ws(server: str, query: str = "?camera=scene") -> ClientConnection:
    return connect(server.replace("http://", "ws://") + "/stream" + query, open_timeout=10)


def _closed_with(ws: ClientConnection) -> tuple[int, str]:
    with pytest.raises(ConnectionClosed) as info:
        for _ in range(5):
            ws.recv(timeout=20)
    assert info.value.rcvd is not None, "the server dropped the connection without a close code"
    return info.value.rcvd.code, info.value.rcvd.reason


WS_CLOSES: dict[str, tuple[list[str | bytes], int, str]] = {
    "text garbage": (["}{ not json"], 1007, "not JSON"),
    "text json array": (["[1, 2]"], 1003, "JSON objects"),
    "unknown option key": (['{"zoom": 2}'], 1007, "unknown key"),
    "conf over 1": (['{"conf": 2}'], 1007, "conf"),
    "unknown method": (['{"method": "magic"}'], 1007, "method"),
    "seq not an integer": (['{"seq": "one"}'], 1007, "seq"),
    "classes not strings": (['{"classes": [1, 2]}'], 1007, "classes"),
    "classes a number": (['{"classes": 5}'], 1007, "classes"),
    "sigma_px a string": (['{"sigma_px": "wide"}'], 1007, ""),
    # Strict types: a number is a JSON number, not a string or a boolean.
    "conf a numeric string": (['{"conf": "0.5"}'], 1007, "conf"),
    "conf a boolean": (['{"conf": true}'], 1007, "conf"),
    "sigma_px a boolean": (['{"sigma_px": true}'], 1007, "sigma_px"),
    "seq a boolean": (['{"seq": true}'], 1007, "seq"),
    "wait_for_ack a string": (['{"wait_for_ack": "yes"}'], 1007, "wait_for_ack"),
    "oversized binary message": ([b"\xff\xd8\xff" + b"\0" * int(WS_MB * 1024 * 1024)], 1009,
                                 "limit"),
}


@pytest.mark.parametrize("name", list(WS_CLOSES))
def test_stream_protocol_violation_closes_with_code(
    name: str, server: str, http: httpx.Client, valid_jpeg: bytes
) -> None:
    messages, code, reason = WS_CLOSES[name]
    with _ws(server) as ws:
        for message in messages:
            ws.send(message)
        got_code, got_reason = _closed_with(ws)
    assert got_code == code
    assert reason in got_reason
    assert "not supported between" not in got_reason  # a reason for the client, not Python's
    assert_still_serving(http, valid_jpeg)


@pytest.mark.parametrize("query,code", [("?camera=nope", 4404), ("?camera=../etc/passwd", 4404)])
def test_stream_unknown_camera_refused(
    query: str, code: int, server: str, http: httpx.Client, valid_jpeg: bytes
) -> None:
    with _ws(server, query) as ws:
        got_code, reason = _closed_with(ws)
    assert got_code == code and "unknown camera" in reason
    assert_still_serving(http, valid_jpeg)


@pytest.mark.parametrize(
    "frame,code",
    [(b"", "empty_body"), (b"not an image at all", "not_an_image"),
     (NOISE_JPEG[:500], "invalid_image"), (png_claiming(100_000, 100_000), "too_many_pixels")],
    ids=["empty", "not an image", "truncated jpeg", "png bomb"],
)
def test_stream_bad_frame_gets_an_error_and_goes_on(
    frame: bytes, code: str, server: str, valid_jpeg: bytes
) -> None:
    with _ws(server) as ws:
        ws.send('{"seq": 41}')
        ws.send(frame)
        bad = json.loads(ws.recv(timeout=20))
        assert bad["seq"] == 41 and bad["error"]["error"] == code and bad["error"]["detail"]
        ws.send(valid_jpeg)
        good = json.loads(ws.recv(timeout=30))
    assert "error" not in good and any(o["label"] == "person" for o in good["objects"])


def test_stream_unknown_class_closes_before_any_frame_is_run(
    server: str, http: httpx.Client, valid_jpeg: bytes
) -> None:
    # Like any bad option value: refused when the options arrive, before a detector run.
    with _ws(server) as ws:
        ws.send('{"classes": "unicorn"}')
        with pytest.raises(ConnectionClosed) as info:
            ws.recv(timeout=20)
    assert info.value.rcvd is not None and info.value.rcvd.code == 1007
    assert "unicorn" in info.value.rcvd.reason
    with _ws(server) as ws:
        ws.send('{"classes": "person"}')
        ws.send(valid_jpeg)
        good = json.loads(ws.recv(timeout=30))
    assert [o["label"] for o in good["objects"]] == ["person"]


def test_stream_client_gone_mid_stream(
    server: str, http: httpx.Client, valid_jpeg: bytes
) -> None:
    active = r"^mohe_active_streams (\S+)"
    for abrupt in (False, True):
        with _ws(server) as ws:
            for _ in range(3):
                ws.send(valid_jpeg)
            if abrupt:
                # No close frame: the TCP connection just goes away while frames are in flight.
                ws.socket.shutdown(socket.SHUT_RDWR)
        deadline = time.monotonic() + 15
        while _metric(http, active) != 0:
            assert time.monotonic() < deadline, "the stream was never released"
            time.sleep(0.05)
    assert_still_serving(http, valid_jpeg)
    with _ws(server) as ws:
        ws.send(valid_jpeg)
        assert "objects" in json.loads(ws.recv(timeout=30))

"""The uvicorn server mohe runs under: the WebSocket text-message gate of its protocol
(app.server.protocols.TextMessageGate), and connections that outlive an unhandled error."""

from __future__ import annotations

from collections.abc import Callable

import httpx
import pytest
from fastapi import FastAPI
from support import live_server, open_raw_stream

from app.server.protocols import TextMessageGate


def frame(payload_len: int, opcode: int = 0x1, *, fin: bool = True, masked: bool = True) -> bytes:
    """A client frame: header (7-, 16- or 64-bit length) and a payload of spaces."""
    first = (0x80 if fin else 0) | opcode
    mask_bit = 0x80 if masked else 0
    if payload_len < 126:
        head = bytes([first, mask_bit | payload_len])
    elif payload_len < 1 << 16:
        head = bytes([first, mask_bit | 126]) + payload_len.to_bytes(2, "big")
    else:
        head = bytes([first, mask_bit | 127]) + payload_len.to_bytes(8, "big")
    return head + (b"\x00" * 4 if masked else b"") + b" " * payload_len


def feed(gate: TextMessageGate, data: bytes, chunk: int) -> int | None:
    """Feed ``data`` in ``chunk``-byte pieces; the first over-limit size reported."""
    for k in range(0, len(data), chunk):
        size = gate.over_limit(data[k : k + chunk])
        if size is not None:
            return size
    return None


@pytest.mark.parametrize("chunk", [1, 3, 7, 1000, 1 << 20])
def test_small_messages_pass_and_a_large_text_is_caught_at_its_header(chunk: int) -> None:
    stream = (frame(100) + frame(4096) + frame(70_000, 0x2) + frame(0, 0x9)
              + frame(300, 0x1, masked=False))
    gate = TextMessageGate(4096)
    assert feed(gate, stream, chunk) is None
    # Only the 14-byte header of a 19 MB text frame: enough to refuse it.
    assert feed(gate, frame(19 << 20)[:14], chunk) == 19 << 20


def test_a_fragmented_text_message_counts_its_frames_together() -> None:
    gate = TextMessageGate(4096)
    stream = frame(3000, 0x1, fin=False) + frame(0, 0xA) + frame(3000, 0x0, fin=False)
    assert gate.over_limit(stream) == 6000


def test_binary_fragments_are_not_text() -> None:
    gate = TextMessageGate(4096)
    stream = frame(3000, 0x2, fin=False) + frame(70_000, 0x0) + frame(10)
    assert gate.over_limit(stream) is None


def test_after_a_refusal_the_rest_of_the_frame_is_drained_unkept() -> None:
    gate = TextMessageGate(4096)
    data = frame(10_000)
    assert gate.over_limit(data[:1000]) == 10_000  # header + 986 payload bytes
    assert not gate.drain(data[1000:5000])
    assert gate.drain(data[5000:])  # every payload byte has arrived: safe to close now



def _local_port(response: httpx.Response) -> int:
    """The client-side port of the connection that carried ``response``."""
    port: int = response.extensions["network_stream"].get_extra_info("client_addr")[1]
    return port


def test_an_unhandled_error_is_a_json_500_and_the_connection_stays_usable(
    app_for: Callable[..., FastAPI],
) -> None:
    app = app_for()

    async def broken() -> None:
        raise RuntimeError("a bug in a route")

    app.add_api_route("/broken", broken, methods=["GET", "POST"])
    ports: set[int] = set()
    with live_server(app) as base, httpx.Client(base_url=base) as client:
        answers = []
        for method, path in [("GET", "/healthz"), ("GET", "/broken"), ("GET", "/healthz"),
                             ("POST", "/broken"), ("GET", "/cameras")]:
            answers.append(client.request(method, path, content=b"x" * 10_000
                                          if method == "POST" else None))
            ports.add(_local_port(answers[-1]))
    first, failed, after, posted, last = answers
    assert failed.status_code == 500
    assert failed.json() == {"error": "internal_error",
                             "detail": "RuntimeError (see the server log)"}
    assert "close" not in failed.headers.get("connection", "")
    assert after.status_code == 200 and posted.status_code == 500 and last.status_code == 200
    # One connection carried all five: the server kept it open after each 500.
    assert first.status_code == 200 and len(ports) == 1, ports


def test_a_refused_text_message_is_read_on_only_so_far_before_the_connection_is_cut(
    app_for: Callable[..., FastAPI],
) -> None:
    """The server closes at the header of a 19 MB text message and reads on only up to
    REFUSED_DRAIN_BYTES of it, or for REFUSED_DRAIN_S (for its close frame to arrive), then
    cuts the connection: the sender never gets the whole 19 MB through."""
    with live_server(app_for()) as url, open_raw_stream(url) as sock:
        total = 19 << 20
        sock.sendall(bytes([0x81, 0x80 | 127]) + total.to_bytes(8, "big") + b"\x00" * 4)
        sent, chunk, cut = 0, b" " * (64 << 10), False
        try:
            while sent < total:
                sent += sock.send(chunk)
        except OSError:
            cut = True  # the point
    assert cut and sent < total, sent

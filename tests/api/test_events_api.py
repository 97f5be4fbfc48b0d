"""WS /events on a real uvicorn: frame summaries for /estimate and /stream, track events
(started, settled with height and σ, ended), camera filter, refusals."""

from __future__ import annotations

import base64
import contextlib
import json
import os
import socket
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi import FastAPI
from scenes import encode, render_people, render_person, scene_profile
from support import live_server, make_settings
from videos import walking_person_frames
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import ClientConnection, connect


def _events(base: str, query: str = "", **headers: str) -> ClientConnection:
    ws = connect(base.replace("http://", "ws://") + f"/events{query}", open_timeout=10,
                 additional_headers=headers or None)
    return ws


def _next(ws: ClientConnection, kind: str, timeout_s: float = 30.0) -> dict[str, Any]:
    """The next message of type ``kind`` (others skipped)."""
    deadline = time.monotonic() + timeout_s
    while True:
        message: dict[str, Any] = json.loads(ws.recv(timeout=deadline - time.monotonic()))
        if message["type"] == kind:
            return message


def test_estimate_frames_are_summarised(url: str) -> None:
    frame = encode(render_person(scene_profile(), distance_m=8.0, height_m=1.7))
    with _events(url) as ws:
        hello = json.loads(ws.recv(timeout=10))
        assert hello == {"type": "subscribed", "camera": None, "queue_size": 256}
        body = httpx.post(f"{url}/estimate?camera=scene", content=frame, timeout=60).json()
        event = _next(ws, "frame")
    assert event["camera"] == "scene" and event["stream"] == "estimate"
    assert event["seq"] == 1
    labels = [o["label"] for o in body["objects"]]
    assert event["counts"] == {"person": len(labels)} and len(labels) >= 1
    assert event["objects"] == len(labels)
    assert event["measured"] == sum(o["height_m"] is not None for o in body["objects"])
    assert abs(event["time"] - time.time()) < 60
    assert (event["width"], event["height"]) == (1280, 720)


def test_stream_tracks_start_settle_and_end(url: str) -> None:
    frames = [encode(f) for f in walking_person_frames(8)]
    track_events: list[dict[str, Any]] = []
    with _events(url, "?camera=scene") as events:
        json.loads(events.recv(timeout=10))
        ws_url = url.replace("http://", "ws://") + "/stream?camera=scene"
        with connect(ws_url, max_size=None, open_timeout=10) as stream:
            for jpeg in frames:
                stream.send(jpeg)
                json.loads(stream.recv(timeout=60))
        # the stream has closed: every track it started ends
        while not track_events or any(
            not any(e["event"] == "ended" and e["track_id"] == s["track_id"]
                    for e in track_events)
            for s in track_events if s["event"] == "started"
        ):
            track_events.append(_next(events, "track"))
    ended = max((e for e in track_events if e["event"] == "ended"), key=lambda e: e["frames"])
    mine = [e for e in track_events if e["track_id"] == ended["track_id"]]
    assert [e["event"] for e in mine] == ["started", "settled", "ended"]
    started, settled, _ = mine
    assert started["stream"].startswith("stream-") and started["label"] == "person"
    assert settled["height_m"] == pytest.approx(1.75, rel=0.05)
    assert 0 < settled["height_sigma_m"] <= 0.06
    assert ended["frames"] == 8 and ended["settled"] is True
    assert ended["stream"] == started["stream"]
    history = httpx.get(f"{url}/cameras/scene/tracks").json()["tracks"]
    assert {t["track_id"] for t in history if t["ended"]} >= {ended["track_id"]}
    csv_text = httpx.get(f"{url}/cameras/scene/tracks?format=csv").text
    header, *rows = csv_text.splitlines()
    assert header.split(",")[:4] == ["camera", "stream", "track_id", "label"]
    assert f"scene,{ended['stream']},{ended['track_id']},person,8," in "\n".join(rows)


def test_rejected_objects_make_no_track_and_no_track_event(url: str) -> None:
    # A 3.2 m "person" beside a 1.75 m one: the screen rejects it, so it is in no track.
    frame = encode(render_people(scene_profile(), [(8.0, 1.75, -1.5), (9.0, 3.2, 2.0)]))
    track_events: list[dict[str, Any]] = []
    with _events(url, "?camera=scene") as events:
        json.loads(events.recv(timeout=10))
        ws_url = url.replace("http://", "ws://") + "/stream?camera=scene"
        with connect(ws_url, max_size=None, open_timeout=10) as stream:
            for _ in range(4):
                stream.send(frame)
                body = json.loads(stream.recv(timeout=60))
        assert "implausible_height" in {o["reason"] for o in body["objects"]}
        while not any(e["event"] == "ended" for e in track_events):
            track_events.append(_next(events, "track"))
    assert track_events and all(e["track_id"] > 0 for e in track_events), track_events
    history = httpx.get(f"{url}/cameras/scene/tracks").json()["tracks"]
    assert history and all(t["track_id"] > 0 for t in history), history


def test_camera_filter(url: str) -> None:
    frame = encode(render_person(scene_profile(), distance_m=8.0, height_m=1.7))
    with _events(url, "?camera=mohe-paper-00") as paper, _events(url) as every:
        json.loads(paper.recv(timeout=10))
        json.loads(every.recv(timeout=10))
        httpx.post(f"{url}/estimate?camera=scene", content=frame, timeout=60)
        assert _next(every, "frame")["camera"] == "scene"
        with pytest.raises(TimeoutError):
            paper.recv(timeout=1.0)


def test_unknown_camera_and_missing_key_are_refused(
    app_for: Callable[..., FastAPI]
) -> None:
    with live_server(app_for(api_key="k" * 16)) as base:
        # No key: refused at the handshake (app.api.guard), a JSON 401.
        with pytest.raises(InvalidStatus) as refused:
            _events(base, "?camera=scene")
        assert refused.value.response.status_code == 401
        with _events(base, "?camera=nope", **{"X-API-Key": "k" * 16}) as ws, \
                pytest.raises(ConnectionClosed) as info:
            ws.recv(timeout=10)
        assert info.value.rcvd is not None and info.value.rcvd.code == 4404
        with _events(base, "?camera=scene", **{"X-API-Key": "k" * 16}) as ws:
            assert json.loads(ws.recv(timeout=10))["type"] == "subscribed"
        # a browser, which cannot set headers, brings a single-use ticket as a subprotocol
        ticket = httpx.post(f"{base}/ws-ticket", headers={"X-API-Key": "k" * 16}).json()
        with connect(base.replace("http://", "ws://") + "/events", open_timeout=10,
                     subprotocols=ticket["protocols"]) as ws:
            assert json.loads(ws.recv(timeout=10))["type"] == "subscribed"
        assert httpx.get(f"{base}/cameras/scene/tracks").status_code == 401
        assert httpx.get(f"{base}/cameras/scene/latest.jpg").status_code == 401


def test_latest_jpeg_needs_a_frame(url: str) -> None:
    r = httpx.get(f"{url}/cameras/scene/latest.jpg")
    assert r.status_code == 404 and r.json()["error"] == "no_result_yet"
    assert httpx.get(f"{url}/cameras/nope/tracks").status_code == 404


# --- /events limits: its own consumer count, no idle timeout, pings -------------------------

def _stream(base: str) -> ClientConnection:
    return connect(base.replace("http://", "ws://") + "/stream?camera=scene", open_timeout=10)


def _close_code(ws: ClientConnection, timeout_s: float) -> int | None:
    """The close code ``ws`` gets within ``timeout_s`` (skipping messages), else None."""
    deadline = time.monotonic() + timeout_s
    try:
        while (left := deadline - time.monotonic()) > 0:
            ws.recv(timeout=left)
    except TimeoutError:
        return None
    except ConnectionClosed as closed:
        return closed.rcvd.code if closed.rcvd is not None else 1006
    return None


def test_a_silent_events_consumer_outlives_the_stream_idle_timeout(
    app_for: Callable[..., FastAPI], calibrations: Path,
) -> None:
    limits = {"stream_idle_timeout_s": 0.5, "ws_ping_interval_s": 0.2, "ws_ping_timeout_s": 2.0}
    settings = make_settings(calibrations, **limits)
    with live_server(app_for(**limits), settings) as base, \
            _events(base) as events, _stream(base) as stream:
        assert json.loads(events.recv(timeout=10))["type"] == "subscribed"
        # The stream that sends nothing is closed (4408); the consumer, which never sends
        # anything, is kept: the server's pings (answered by the client) show it is there.
        assert _close_code(stream, 5.0) == 4408
        # Two more silent streams, one after the other, closed the same way: the consumer
        # has outlived three stream idle timeouts (seven ping intervals) by the server's clock.
        for _ in range(2):
            with _stream(base) as again:
                assert _close_code(again, 5.0) == 4408
        frame = encode(render_person(scene_profile(), distance_m=8.0, height_m=1.7))
        assert httpx.post(f"{base}/estimate", content=frame, timeout=60).status_code == 200
        assert _next(events, "frame", timeout_s=10)["camera"] == "scene"


def test_events_consumers_have_their_own_limit_apart_from_stream_slots(
    app_for: Callable[..., FastAPI], calibrations: Path,
) -> None:
    limits = {"max_streams_per_client": 1, "max_event_consumers": 3}
    with live_server(app_for(**limits), make_settings(calibrations, **limits)) as base, \
            contextlib.ExitStack() as held:
        consumers = [held.enter_context(_events(base)) for _ in range(3)]
        for ws in consumers:
            assert json.loads(ws.recv(timeout=10))["type"] == "subscribed"
        with pytest.raises(InvalidStatus) as refused:
            _events(base)
        assert refused.value.response.status_code == 503
        body = json.loads(refused.value.response.body)
        assert body["error"] == "too_many_event_consumers"
        assert "MOHE_MAX_EVENT_CONSUMERS" in body["detail"]
        # Three consumers from this address, and its one /stream slot is still free.
        stream = held.enter_context(_stream(base))
        frame = encode(render_person(scene_profile(), distance_m=8.0, height_m=1.7))
        stream.send(frame)
        assert "objects" in json.loads(stream.recv(timeout=30))
        consumers[0].close()
        with _events_once_free(base) as again:  # a consumer's slot is given back when it leaves
            assert json.loads(again.recv(timeout=10))["type"] == "subscribed"


def _events_once_free(base: str, timeout_s: float = 10.0) -> ClientConnection:
    """An /events consumer as soon as the server has a slot for it (a consumer that just
    left gives its slot back once the server has seen it close)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return _events(base)
        except InvalidStatus as refused:
            assert refused.response.status_code == 503
            assert time.monotonic() < deadline, "the consumer's slot never came back"
            time.sleep(0.02)


def _read_frame(sock: socket.socket) -> tuple[int, bytes]:
    """One unmasked server frame: (opcode, payload)."""
    def exactly(n: int) -> bytes:
        data = b""
        while len(data) < n:
            chunk = sock.recv(n - len(data))
            if not chunk:
                raise ConnectionError("closed")
            data += chunk
        return data

    head = exactly(2)
    length = head[1] & 0x7F
    if length == 126:
        length = int.from_bytes(exactly(2), "big")
    elif length == 127:
        length = int.from_bytes(exactly(8), "big")
    return head[0] & 0x0F, exactly(length)


def test_an_events_consumer_that_stops_answering_pings_is_closed(
    app_for: Callable[..., FastAPI], calibrations: Path,
) -> None:
    limits = {"ws_ping_interval_s": 0.3, "ws_ping_timeout_s": 0.5}
    with live_server(app_for(**limits), make_settings(calibrations, **limits)) as base:
        port = httpx.URL(base).port
        assert port is not None
        with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
            key = base64.b64encode(os.urandom(16)).decode()
            sock.sendall((f"GET /events HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
                          "Upgrade: websocket\r\nConnection: Upgrade\r\n"
                          f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
                          ).encode())
            head = b""
            while b"\r\n\r\n" not in head:
                head += sock.recv(1)
            assert head.startswith(b"HTTP/1.1 101")
            start = time.monotonic()
            opcodes = []
            while True:  # never a pong: the server gives up on this peer
                opcode, payload = _read_frame(sock)
                opcodes.append(opcode)
                if opcode == 0x8:
                    break
            elapsed = time.monotonic() - start
    assert 0x9 in opcodes  # a ping, unanswered
    assert int.from_bytes(payload[:2], "big") == 1011
    assert elapsed < 5.0

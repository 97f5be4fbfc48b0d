"""WS /stream with ``people`` in its JSON messages: keypoints per stream, strict values."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi import FastAPI
from support import REPO, live_server
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

POSE_MODEL = REPO / "models" / "movenet-lightning" / "movenet-lightning.onnx"


@pytest.fixture(scope="module")
def url(module_app_for: Callable[..., FastAPI]) -> Iterator[str]:
    """One server for the tests that only stream to it (each on a connection of its own)."""
    with live_server(module_app_for()) as base:
        yield base


def _ws(base: str) -> ClientConnection:
    return connect(base.replace("http://", "ws://") + "/stream?camera=scene", max_size=None,
                   open_timeout=10)


def _recv(ws: ClientConnection) -> dict[str, Any]:
    message: dict[str, Any] = json.loads(ws.recv(timeout=30))
    return message


@pytest.mark.skipif(not POSE_MODEL.is_file(),
                    reason=f"no MoveNet model at {POSE_MODEL} (mohe models fetch)")
def test_people_can_be_switched_mid_stream(url: str, frame_jpeg: bytes) -> None:
    with _ws(url) as ws:
        ws.send(frame_jpeg)
        box = _recv(ws)
        ws.send(json.dumps({"people": "keypoints"}))
        ws.send(frame_jpeg)
        keypoints = _recv(ws)
        ws.send(json.dumps({"people": "box"}))
        ws.send(frame_jpeg)
        box_again = _recv(ws)
    assert box["objects"] and all("measured_from" not in o for o in box["objects"])
    assert [o["measured_from"] for o in keypoints["objects"]] == ["box"] * len(box["objects"])
    assert keypoints["timings_ms"]["pose"] > 0 and "pose" not in box_again["timings_ms"]
    assert all("measured_from" not in o for o in box_again["objects"])


@pytest.mark.parametrize("value", ["skeleton", 1, True, None])
def test_a_bad_people_value_closes_1007(url: str, value: object) -> None:
    with _ws(url) as ws:
        ws.send(json.dumps({"people": value}))
        with pytest.raises(ConnectionClosed) as info:
            ws.recv(timeout=10)
    assert info.value.rcvd is not None and info.value.rcvd.code == 1007
    assert "people" in info.value.rcvd.reason


def test_a_missing_pose_model_closes_1007_with_the_fix(
    app_for: Callable[..., FastAPI], tmp_path: Path
) -> None:
    with live_server(app_for(home=tmp_path / "empty-home")) as base, _ws(base) as ws:
        ws.send(json.dumps({"people": "keypoints"}))
        with pytest.raises(ConnectionClosed) as info:
            ws.recv(timeout=10)
    assert info.value.rcvd is not None and info.value.rcvd.code == 1007
    reason = info.value.rcvd.reason
    assert reason.startswith("people 'keypoints' needs the pose model movenet-lightning")
    assert "mohe models fetch" in reason

"""WS /stream: encoded frames in, one JSON result per processed frame out; latest frame wins."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from dataclasses import dataclass, field, replace
from typing import Any

import orjson
from fastapi import APIRouter, WebSocket
from starlette.websockets import WebSocketDisconnect, WebSocketState

from app.api.deps import check_api_key, state_of
from app.api.routes.estimate import run_frame, split_classes
from app.api.state import CameraEntry, ServiceState
from app.core.errors import MoheError
from app.pipeline.estimate import EstimateOptions, resolve_classes

router = APIRouter()
log = logging.getLogger("mohe")

#: Close codes: RFC 6455 for protocol problems, 4000 + HTTP status for service refusals.
CLOSE_UNSUPPORTED = 1003
CLOSE_INVALID_PAYLOAD = 1007
CLOSE_TOO_BIG = 1009
_OPTION_KEYS = frozenset({"conf", "classes", "method", "input_mode", "sigma_px"})
_MESSAGE_KEYS = _OPTION_KEYS | {"seq", "ack", "wait_for_ack"}


class ProtocolViolation(Exception):
    """Ends the stream with a WebSocket close code and a reason."""

    def __init__(self, code: int, reason: str) -> None:
        super().__init__(reason)
        self.code = code
        self.reason = reason


@dataclass
class Mailbox:
    """A one-slot box: a new frame replaces a waiting one, which counts as dropped."""

    frame: tuple[int, bytes] | None = None
    dropped: int = 0
    closed: bool = False
    ready: asyncio.Event = field(default_factory=asyncio.Event)

    def put(self, seq: int, data: bytes) -> bool:
        """Leave the frame; True when it replaced one that was still waiting."""
        replaced = self.frame is not None
        if replaced:
            self.dropped += 1
        self.frame = (seq, data)
        self.ready.set()
        return replaced

    def close(self) -> None:
        self.closed = True
        self.ready.set()

    async def take(self) -> tuple[int, bytes] | None:
        """The newest frame, waiting for one; None once closed and empty."""
        while self.frame is None:
            if self.closed:
                return None
            self.ready.clear()
            await self.ready.wait()
        frame, self.frame = self.frame, None
        return frame


@dataclass
class StreamSession:
    """One connection's options and flow control.

    wait_for_ack: after each result, send no other until the client answers ``{"ack": n}``;
    frames that arrive meanwhile replace each other, so a slow reader gets fresh results
    rather than ones queued in socket buffers.
    """

    options: EstimateOptions = field(default_factory=EstimateOptions)
    wait_for_ack: bool = False
    acked: asyncio.Event = field(default_factory=asyncio.Event)


def _integer(payload: dict[str, Any], key: str) -> int | None:
    value = payload.pop(key, None)
    if value is not None and (not isinstance(value, int) or isinstance(value, bool)):
        raise ProtocolViolation(CLOSE_INVALID_PAYLOAD, f"{key} must be an integer, got {value!r}")
    return value


def parse_text(text: str, session: StreamSession) -> int | None:
    """Apply a text message — a JSON object of options, ``wait_for_ack``, an ``ack`` and/or
    the next frame's ``seq`` — to the session; returns that ``seq``."""
    try:
        payload = orjson.loads(text)
    except orjson.JSONDecodeError as exc:
        raise ProtocolViolation(CLOSE_INVALID_PAYLOAD, f"text message is not JSON: {exc}") from exc
    if not isinstance(payload, dict):
        raise ProtocolViolation(CLOSE_UNSUPPORTED, "text messages must be JSON objects")
    unknown = set(payload) - _MESSAGE_KEYS
    if unknown:
        raise ProtocolViolation(
            CLOSE_INVALID_PAYLOAD,
            f"unknown key(s) {', '.join(sorted(unknown))}; allowed: "
            f"{', '.join(sorted(_MESSAGE_KEYS))}",
        )
    seq = _integer(payload, "seq")
    if _integer(payload, "ack") is not None:
        session.acked.set()
    if "wait_for_ack" in payload:
        wait = payload.pop("wait_for_ack")
        if not isinstance(wait, bool):
            raise ProtocolViolation(
                CLOSE_INVALID_PAYLOAD, f"wait_for_ack must be true or false, got {wait!r}"
            )
        session.wait_for_ack = wait
        if not wait:
            session.acked.set()
    if "classes" in payload:
        classes = payload["classes"]
        if isinstance(classes, str):
            classes = [classes]
        if classes is not None and not (
            isinstance(classes, list) and all(isinstance(c, str) for c in classes)
        ):
            detail = f"classes must be a string or a list of strings, got {classes!r}"
            raise ProtocolViolation(CLOSE_INVALID_PAYLOAD, detail[:120])
        payload["classes"] = split_classes(classes)
    try:
        session.options = replace(session.options, **payload)
    except (MoheError, TypeError) as exc:
        raise ProtocolViolation(CLOSE_INVALID_PAYLOAD, str(exc)[:120]) from exc
    return seq


async def _receive(
    websocket: WebSocket, box: Mailbox, session: StreamSession, limit: int,
    state: ServiceState, entry: CameraEntry,
) -> None:
    counted = 0
    next_seq: int | None = None
    while True:
        message = await websocket.receive()
        if message["type"] == "websocket.disconnect":
            return
        text, data = message.get("text"), message.get("bytes")
        if text is not None:
            seq = parse_text(text, session)
            try:
                resolve_classes(session.options.classes, state.detector_for(entry).class_names)
            except MoheError as exc:
                raise ProtocolViolation(CLOSE_INVALID_PAYLOAD, exc.detail[:120]) from exc
            next_seq = seq if seq is not None else next_seq
            continue
        if data is None:
            continue
        if len(data) > limit:
            raise ProtocolViolation(
                CLOSE_TOO_BIG, f"frame of {len(data)} bytes is over the {limit}-byte limit"
            )
        counted += 1
        seq = next_seq if next_seq is not None else counted
        next_seq = None
        if box.put(seq, data):
            entry.frames_dropped += 1
            state.metrics.dropped.labels(entry.id).inc()


async def _process(
    websocket: WebSocket, box: Mailbox, session: StreamSession, state: ServiceState,
    entry: CameraEntry,
) -> None:
    assert entry.profile is not None
    factory = state.tracker_factory
    tracker = factory(entry.profile) if factory is not None else None
    while (item := await box.take()) is not None:
        seq, data = item
        try:
            body, _ = await run_frame(
                state, entry, data, session.options, annotate=False, tracker=tracker
            )
            message = {"seq": seq, **body, "dropped": box.dropped}
        except MoheError as exc:
            message = {"seq": seq, "error": exc.to_dict(), "dropped": box.dropped}
        session.acked.clear()
        await websocket.send_text(orjson.dumps(message).decode())
        if session.wait_for_ack:
            await session.acked.wait()


async def _process_or_close(
    websocket: WebSocket, box: Mailbox, session: StreamSession, state: ServiceState,
    entry: CameraEntry,
) -> None:
    """Run the processor; a bug in it ends this stream with 1011, never the server."""
    try:
        await _process(websocket, box, session, state, entry)
    except (WebSocketDisconnect, asyncio.CancelledError):
        raise
    except Exception:
        if websocket.client_state != WebSocketState.CONNECTED:
            return  # the client left while a result was being sent
        log.exception("stream processor for camera %s failed", entry.id)
        with contextlib.suppress(Exception):
            await websocket.close(code=1011, reason="internal error (see the server log)")


@router.websocket("/stream")
async def stream(websocket: WebSocket, camera: str | None = None) -> None:
    """Stream frames (binary messages); an optional first text message carries JSON options."""
    state = state_of(websocket)
    await websocket.accept()
    try:
        check_api_key(websocket, state.settings.api_key)
        entry = state.camera(camera)
    except MoheError as exc:
        await websocket.close(code=4000 + exc.status, reason=exc.detail[:120])
        return
    box = Mailbox()
    session = StreamSession()
    limit = int(state.settings.stream_max_message_mb * 1024 * 1024)
    state.metrics.active_streams.inc()
    worker = asyncio.create_task(_process_or_close(websocket, box, session, state, entry))
    try:
        await _receive(websocket, box, session, limit, state, entry)
    except ProtocolViolation as exc:
        with contextlib.suppress(Exception):
            await websocket.close(code=exc.code, reason=exc.reason[:120])
    except WebSocketDisconnect:
        pass
    except Exception:
        log.exception("stream receiver for camera %s failed", entry.id)
        with contextlib.suppress(Exception):
            await websocket.close(code=1011, reason="internal error (see the server log)")
    finally:
        # Nobody is listening any more: stop processing rather than finish the waiting frame.
        box.close()
        worker.cancel()
        with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect, RuntimeError):
            await worker
        state.metrics.active_streams.dec()
        if websocket.client_state == WebSocketState.CONNECTED:
            with contextlib.suppress(Exception):
                await websocket.close()

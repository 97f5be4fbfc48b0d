"""WS /stream: encoded frames in, one JSON result per processed frame out; latest frame wins.

Each frame is measured with the camera's profile as it is when the frame's turn comes (a
PUT, an ROI or a reload applies from the next frame on); a stream whose camera is removed
is closed with 4404.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from dataclasses import dataclass, field

import orjson
from fastapi import APIRouter, WebSocket
from pydantic import ValidationError
from starlette.websockets import WebSocketDisconnect, WebSocketState

from app.api.deps import service_of
from app.api.runtime import runtime_of
from app.api.tickets import accepted_subprotocol
from app.core.errors import MoheError, validation_detail
from app.pipeline.camera_registry import CameraEntry
from app.pipeline.options import EstimateOptions, StreamMessage
from app.pipeline.service import MeasureService

router = APIRouter()
log = logging.getLogger("mohe")

#: Close codes: RFC 6455 for protocol problems, 4000 + HTTP status for service refusals.
CLOSE_UNSUPPORTED = 1003
CLOSE_INVALID_PAYLOAD = 1007
CLOSE_TOO_BIG = 1009
CLOSE_CAMERA_REMOVED = 4404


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


def parse_text(text: str, session: StreamSession) -> int | None:
    """Apply a text message — a JSON object of options, ``wait_for_ack``, an ``ack`` and/or
    the next frame's ``seq`` (`StreamMessage`, parsed strictly) — to the session; returns
    that ``seq``."""
    try:
        message = StreamMessage.model_validate_json(text, strict=True)
    except ValidationError as exc:
        errors = exc.errors()
        if errors and errors[0].get("type") == "json_invalid":
            raise ProtocolViolation(
                CLOSE_INVALID_PAYLOAD, f"text message is not JSON: {errors[0].get('msg')}"
            ) from exc
        if errors and errors[0].get("type") == "model_type":
            detail = "text messages must be JSON objects"
            raise ProtocolViolation(CLOSE_UNSUPPORTED, detail) from exc
        detail = validation_detail(exc, allowed=StreamMessage.model_fields)
        raise ProtocolViolation(CLOSE_INVALID_PAYLOAD, detail[:120]) from exc
    if message.ack is not None:
        session.acked.set()
    if message.wait_for_ack is not None:
        session.wait_for_ack = message.wait_for_ack
        if not message.wait_for_ack:
            session.acked.set()
    updates = message.updates()
    if updates:
        session.options = session.options.model_copy(update=updates)
    return message.seq


def current_entry(service: MeasureService, entry: CameraEntry) -> CameraEntry | None:
    """The camera's entry now (its latest profile), None once it is removed; a camera
    whose new profile failed to load keeps serving the one it had."""
    now = service.cameras.get(entry.id)
    if now is None:
        return None
    return now if now.profile is not None else entry


async def _receive(
    websocket: WebSocket, box: Mailbox, session: StreamSession, limit: int,
    service: MeasureService, entry: CameraEntry,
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
            entry = current_entry(service, entry) or entry
            try:
                service.check(entry, session.options)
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
            entry = current_entry(service, entry) or entry
            entry.frames_dropped += 1
            service.metrics.dropped.labels(entry.id).inc()


async def _process(
    websocket: WebSocket, box: Mailbox, session: StreamSession, service: MeasureService,
    entry: CameraEntry,
) -> None:
    tracker = service.new_tracker(entry)
    # The name the event recorder gave this stream's tracker (None: no events recorded).
    name = getattr(tracker, "stream", None)
    while (item := await box.take()) is not None:
        seq, data = item
        now = current_entry(service, entry)
        if now is None:
            return  # removed: the stream is being closed with 4404
        entry = now
        try:
            measured = await service.run_async(data, entry, session.options, tracker=tracker,
                                               stream=name)
            message = {"seq": seq, **measured.body, "dropped": box.dropped}
        except MoheError as exc:
            message = {"seq": seq, "error": exc.to_dict(), "dropped": box.dropped}
        session.acked.clear()
        await websocket.send_text(orjson.dumps(message).decode())
        if session.wait_for_ack:
            await session.acked.wait()


async def _process_or_close(
    websocket: WebSocket, box: Mailbox, session: StreamSession, service: MeasureService,
    entry: CameraEntry,
) -> None:
    """Run the processor; a bug in it ends this stream with 1011, never the server."""
    try:
        await _process(websocket, box, session, service, entry)
    except (WebSocketDisconnect, asyncio.CancelledError):
        raise
    except Exception:
        if websocket.client_state != WebSocketState.CONNECTED:
            return  # the client left while a result was being sent
        log.exception("stream processor for camera %s failed", entry.id)
        with contextlib.suppress(Exception):
            await websocket.close(code=1011, reason="internal error (see the server log)")


async def _close_when_removed(
    websocket: WebSocket, removed: asyncio.Event, box: Mailbox, camera_id: str
) -> None:
    """Close the stream with 4404 once its camera is removed (no frame needs to arrive)."""
    await removed.wait()
    box.close()
    with contextlib.suppress(Exception):
        await websocket.close(code=CLOSE_CAMERA_REMOVED,
                              reason=f"camera {camera_id[:64]!r} was removed")


@router.websocket("/stream")
async def stream(websocket: WebSocket, camera: str | None = None) -> None:
    """Stream frames (binary messages); an optional first text message carries JSON options."""
    service = service_of(websocket)
    # The API key (or a single-use ticket) and the stream limits were checked at the
    # handshake (app.api.guard).
    await websocket.accept(subprotocol=accepted_subprotocol(websocket))
    try:
        entry = service.camera(camera)
    except MoheError as exc:
        await websocket.close(code=4000 + exc.status, reason=exc.detail[:120])
        return
    box = Mailbox()
    session = StreamSession()
    limit = int(service.settings.stream_max_message_mb * 1024 * 1024)
    service.metrics.active_streams.inc()
    removed = asyncio.Event()
    unwatch = runtime_of(websocket).on_removed(entry.id, removed.set)
    worker = asyncio.create_task(_process_or_close(websocket, box, session, service, entry))
    closer = asyncio.create_task(_close_when_removed(websocket, removed, box, entry.id))
    try:
        await _receive(websocket, box, session, limit, service, entry)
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
        unwatch()
        closer.cancel()
        worker.cancel()
        with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect, RuntimeError):
            await worker
        with contextlib.suppress(asyncio.CancelledError):
            await closer
        service.metrics.active_streams.dec()
        if websocket.client_state == WebSocketState.CONNECTED:
            with contextlib.suppress(Exception):
                await websocket.close()

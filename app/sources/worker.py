"""One pulled source: a reader thread that keeps a source open, and hands the newest frame
to the one consumer that asks for it.

States (`SourceStatus.state`):

* ``connecting`` — opening the source for the first time;
* ``live`` — frames are arriving;
* ``reconnecting`` — the source was live and was lost; the next attempt comes after a
  capped exponential backoff (``reason`` says what failed, ``retry_in_s`` when);
* ``error`` — the source could not be opened (``reason`` says why); retried with the same
  backoff, except for a URL that can never work (an unsupported scheme, a file or host the
  `SourcePolicy` refuses: ``retry_in_s`` null);
* ``stopped`` — the worker was stopped (camera removed, service shutting down), or a file
  without ``loop`` reached its end;
* ``behind`` — live, but the service measures fewer frames than ``fps_target`` asks
  (``fps_achieved`` says how many): the newest frame is measured, none is queued.

A source whose frames the service refuses (`SourceWorker.refuse`: over MOHE_MAX_PIXELS or
MOHE_MAX_WORK_MPX, another aspect ratio than its camera's) stops reading and stays in
``error`` with the reason, not retried: a changed profile or source starts it again.

Latest frame wins: the reader decodes (`Capture.grab`) every frame so that a live stream
never lags in its buffers, and converts (`Capture.retrieve`) only a frame the consumer is
waiting for; every other frame read is counted as skipped. A file is played at its own
frame rate, as a camera would deliver it.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from app.core.urls import mask_url, source_kind
from app.pipeline.schedule import lower_this_thread
from app.sources.capture import Backend, Capture, SourceUnavailable, open_capture
from app.sources.policy import CANNOT_OPEN, UNRESTRICTED, SourcePolicy, SourceRefused

log = logging.getLogger("mohe.sources")

#: Checks a source's declared frame size (width, height) on open: why it is refused, or None.
AdmitSize = Callable[[int, int], "str | None"]

SourceState = Literal["connecting", "live", "reconnecting", "stopped", "error", "behind"]
#: Played when a file does not say its frame rate.
_FALLBACK_FILE_FPS = 25.0


@dataclass(frozen=True)
class SourceFrame:
    """One decoded frame: BGR (H, W, 3) uint8, wall-clock ``time_s`` (epoch seconds) when it
    was read, ``media_time_s`` its time in the source, ``index`` its number among frames read."""

    bgr: npt.NDArray[np.uint8]
    time_s: float
    media_time_s: float
    index: int


@dataclass(frozen=True)
class Backoff:
    """Reconnect delays: ``initial_s``, doubled after each failure, at most ``max_s``."""

    initial_s: float = 0.5
    max_s: float = 30.0

    def delay(self, failures: int) -> float:
        """Seconds to wait after ``failures`` failures in a row (≥ 1)."""
        return float(min(self.max_s, self.initial_s * 2.0 ** max(failures - 1, 0)))


@dataclass
class SourceStatus:
    """What `/cameras/{id}` shows of a source; the URL is masked."""

    url: str
    state: SourceState = "connecting"
    reason: str | None = None
    fps_target: float | None = None
    frames_read: int = 0
    frames_measured: int = 0
    frames_skipped: int = 0
    last_frame_time: float | None = None
    reconnects: int = 0
    retry_in_s: float | None = None
    retry_at: float | None = None  # epoch seconds of the latest attempt scheduled
    fps_achieved: float | None = None
    frames_refused: int = 0
    #: Set by the measuring side: a ``live`` source shows as ``behind``.
    behind: bool = False

    def as_dict(self) -> dict[str, object]:
        """The fields; ``state`` ``behind`` for a live source measured slower than its fps;
        ``retry_at`` only while failing, and ``next_retry_in_s``: seconds left now until the
        next attempt (0 while it is under way, None: none will come)."""
        out = dict(vars(self))
        if out.pop("behind") and out["state"] == "live":
            out["state"] = "behind"
        failing = self.state in ("error", "reconnecting") and self.retry_at is not None
        at = self.retry_at if failing else None
        out["retry_at"] = at
        out["next_retry_in_s"] = None if at is None else round(max(0.0, at - time.time()), 1)
        return out


class FrameSlot:
    """A one-frame handoff from the reader thread to one asyncio consumer."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._waiter: tuple[asyncio.AbstractEventLoop, asyncio.Future[SourceFrame | None]] | None
        self._waiter = None
        self._closed = False

    def wanted(self) -> bool:
        """Is a consumer waiting for a frame?"""
        return self._waiter is not None

    def deliver(self, frame: SourceFrame | None) -> bool:
        """Hand ``frame`` (None: the source stopped) to the waiting consumer, if any."""
        with self._lock:
            waiter, self._waiter = self._waiter, None
            if frame is None:
                self._closed = True
        if waiter is None:
            return False
        loop, future = waiter
        try:
            loop.call_soon_threadsafe(_resolve, future, frame)
        except RuntimeError:  # the loop is closed: nobody is waiting any more
            return False
        return True

    async def next(self) -> SourceFrame | None:
        """The next frame the reader converts; None once the source has stopped."""
        loop = asyncio.get_running_loop()
        future: asyncio.Future[SourceFrame | None] = loop.create_future()
        with self._lock:
            if self._closed:
                return None
            self._waiter = (loop, future)
        try:
            return await future
        finally:
            with self._lock:
                if self._waiter is not None and self._waiter[1] is future:
                    self._waiter = None


def _resolve(future: asyncio.Future[SourceFrame | None], frame: SourceFrame | None) -> None:
    if not future.done():
        future.set_result(frame)


class SourceWorker:
    """Reads one source in its own thread; `slot.next()` gives the newest frame.

    url: rtsp://, http(s):// or a file path; loop: replay a file from the start at its end;
    fps: the most frames per second the consumer will ask for (for the status only, the
    consumer paces itself); timeout_s: open and read timeout; backoff: reconnect delays;
    max_failures: give up (state ``error``) after this many failed attempts in a row
    (None: never, as the service does); policy: what may be opened (a source it refuses
    is a permanent ``error``). The status shows ``url`` masked, as it was given (a relative
    file path stays relative).

    Logs one line per change of state or reason (WARNING for ``error`` and
    ``reconnecting`` and for coming back ``live`` after them, INFO otherwise), never one
    per retry.
    """

    def __init__(
        self,
        camera_id: str,
        url: str,
        *,
        loop: bool = False,
        fps: float | None = None,
        backend: Backend = "opencv",
        timeout_s: float = 5.0,
        backoff: Backoff = Backoff(),
        max_failures: int | None = None,
        admit_size: AdmitSize | None = None,
        policy: SourcePolicy = UNRESTRICTED,
        nice: int = 0,
    ) -> None:
        self.camera_id = camera_id
        #: Nice steps the reader thread (and the decoder threads it starts) runs below the
        #: service (MOHE_BACKGROUND_NICE): no client waits for its reading and decoding.
        self.nice = nice
        self._url = url
        self.loop = loop
        self.status = SourceStatus(url=mask_url(url), fps_target=fps)
        self.slot = FrameSlot()
        self._backoff = backoff
        self._backend = backend
        self._timeout_s = timeout_s
        self._max_failures = max_failures
        self._admit_size = admit_size
        self._policy = policy
        self._troubled = False
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._run, name=f"mohe-source-{camera_id}", daemon=True
        )
        self._is_file = False

    def start(self) -> SourceWorker:
        """Start the reader thread (once)."""
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 10.0) -> bool:
        """Ask the reader to stop and wait for it; True when its thread has ended.

        A read blocked on a silent network source ends within the read timeout.
        """
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)
        self.slot.deliver(None)
        return not self._thread.is_alive()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def count_measured(self) -> None:
        """The consumer measured a frame it took."""
        self.status.frames_measured += 1

    def refuse(self, reason: str) -> None:
        """The service refused a frame of this source: stop reading (the thread ends and
        the decoder is freed), state ``error`` with ``reason``, not retried."""
        self.status.frames_refused += 1
        self._stop.set()
        self.status.retry_in_s = None
        self._set("error", reason)
        self.slot.deliver(None)

    def _set(self, state: SourceState, reason: str | None = None) -> None:
        if (state, reason) != (self.status.state, self.status.reason):
            bad = state in ("error", "reconnecting")
            level = logging.WARNING if bad or (state == "live" and self._troubled) else (
                logging.INFO)
            self._troubled = bad or (self._troubled and state != "live")
            log.log(level, "camera %s source %s: %s%s", self.camera_id, self.status.url,
                    state, f" ({reason})" if reason else "")
        self.status.state = state
        self.status.reason = reason

    def _run(self) -> None:
        lower_this_thread(self.nice)  # before the decoder starts threads of its own
        try:
            self._is_file = source_kind(self._url) == "file"
            self._policy.check(self._url)
        except (ValueError, SourceRefused) as exc:
            self.status.retry_in_s = None
            self._set("error", str(exc).removeprefix("source.url: "))
            self.slot.deliver(None)
            return
        failures = 0
        ever_live = False
        try:
            while not self._stop.is_set():
                read_any, reason = self._session()
                if self._stop.is_set():
                    break
                if read_any:
                    ever_live, failures = True, 0
                    if self._is_file and reason is None:
                        if not self.loop:
                            self._set("stopped", "end of file")
                            return
                        continue  # loop: reopen at once
                failures += 1
                reason = reason or "the stream ended or the connection was lost"
                if self._max_failures is not None and failures >= self._max_failures:
                    self._set("error", reason)
                    self.status.retry_in_s = self.status.retry_at = None
                    return
                delay = self._backoff.delay(failures)
                self.status.retry_in_s = round(delay, 3)
                self.status.retry_at = time.time() + delay
                self._set("reconnecting" if ever_live else "error", reason)
                self.status.reconnects += 1
                if self._stop.wait(delay):
                    break
                self.status.retry_in_s = None
        finally:
            if self.status.state != "stopped" and not (
                self.status.state == "error" and self.status.retry_in_s is None
            ):
                self._set("stopped")
            self.slot.deliver(None)

    def _session(self) -> tuple[bool, str | None]:
        """Open the source and read it until it ends, fails or the worker stops.

        Returns (read any frame, why it failed: None for a plain end of stream).
        """
        try:
            capture = open_capture(self._url, backend=self._backend,
                                   timeout_s=self._timeout_s, policy=self._policy,
                                   stop=self._stop)
        except SourceUnavailable as exc:
            return False, str(exc).removeprefix("source.url: ")
        except Exception as exc:  # a decoder library error must not end the worker
            # Its type only: a decoder's message may quote the URL with its password.
            log.debug("camera %s: opening the source failed: %s", self.camera_id,
                      type(exc).__name__)
            return False, CANNOT_OPEN
        refused = self._refused_size(capture)
        if refused is not None:
            capture.release()
            self.refuse(refused)  # before any frame is converted or measured
            return False, refused
        try:
            read_any = self._read(capture)
        except Exception as exc:
            log.debug("camera %s: reading the source failed: %s", self.camera_id,
                      type(exc).__name__)
            return True, f"read failed: {type(exc).__name__}"
        finally:
            capture.release()
        return read_any, None if read_any else "the source delivered no frame"

    def _refused_size(self, capture: Capture) -> str | None:
        size = getattr(capture, "frame_size", None)
        if self._admit_size is None or size is None:
            return None
        try:
            return self._admit_size(*size)
        except Exception:
            log.warning("camera %s: the frame size check failed", self.camera_id, exc_info=True)
            return None

    def _read(self, capture: Capture) -> bool:
        """Read until stopped or the source ends; True when any frame was read."""
        period = 0.0
        if self._is_file:
            period = 1.0 / (capture.native_fps or _FALLBACK_FILE_FPS)
        read_any = False
        next_due = time.monotonic()
        while not self._stop.is_set():
            media_time = capture.grab()
            if media_time is None:
                return read_any
            now = time.time()
            status = self.status
            status.frames_read += 1
            status.last_frame_time = now
            if not read_any:
                read_any = True
                self._set("live")
            if self.slot.wanted():
                try:
                    bgr = capture.retrieve()
                except SourceUnavailable:
                    status.frames_skipped += 1
                else:
                    frame = SourceFrame(bgr, now, media_time, status.frames_read)
                    if not self.slot.deliver(frame):
                        status.frames_skipped += 1
            else:
                status.frames_skipped += 1
            if period:
                # Play a file in real time, as a camera would deliver it.
                next_due += period
                wait = next_due - time.monotonic()
                if wait > 0:
                    self._stop.wait(wait)
                else:
                    next_due = time.monotonic()
        return read_any

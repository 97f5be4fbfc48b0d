"""Opening a source URL for decoding: OpenCV's FFmpeg backend, or PyAV.

Both decode in process with the FFmpeg libraries their wheels ship (no ``ffmpeg`` child
process to leak). A `Capture` splits reading into `grab` (demux and decode the next frame:
always done, so a live stream never lags behind in its buffers) and `retrieve` (convert the
grabbed frame to BGR: done only for frames that will be measured).

What is opened is what a `SourcePolicy` allows (`SourcePolicy.open_target`), with the
decoder options of `DECODER_OPTIONS`; once the service's egress proxy runs (`egress`),
every HTTP(S) connection of a decoder goes through it, and each open holds a lease for
where its source may go. An RTSP source's redirects are checked first, and the decoder
talks to its host through a loopback relay (`app.sources.rtsp`). OpenCV's and FFmpeg's own
logging is off (a source retrying every few seconds would write their lines each time);
the worker logs one line per state change instead. Setting ``OPENCV_LOG_LEVEL`` or
``OPENCV_FFMPEG_LOGLEVEL`` turns theirs back on.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any, Literal, Protocol
from urllib.parse import urlsplit

import cv2
import numpy as np
import numpy.typing as npt

from app.core.urls import source_kind
from app.sources import egress, rtsp
from app.sources.policy import (
    CANNOT_OPEN,
    DECODER_OPTIONS,
    UNRESTRICTED,
    Pins,
    SourcePolicy,
    SourceRefused,
    SourceUnavailable,
)


def decoder_options(proxy: egress.EgressProxy | None) -> dict[str, str]:
    """FFmpeg's options for an open: `DECODER_OPTIONS`, and the proxy when one runs."""
    return {**DECODER_OPTIONS, "http_proxy": proxy.url} if proxy else dict(DECODER_OPTIONS)


def _opencv_options(proxy: egress.EgressProxy | None) -> None:
    """OpenCV's FFmpeg backend reads its options from the environment at every open; they
    are process-wide, so they change only when the proxy starts."""
    value = "|".join(f"{name};{v}" for name, v in decoder_options(proxy).items())
    if os.environ.get("OPENCV_FFMPEG_CAPTURE_OPTIONS") != value:
        os.environ["OPENCV_FFMPEG_CAPTURE_OPTIONS"] = value


# Read by OpenCV's FFmpeg backend when it first initialises (at the first capture).
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # AV_LOG_QUIET
_opencv_options(None)

if "OPENCV_LOG_LEVEL" not in os.environ:
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)

__all__ = ["BACKENDS", "Backend", "Capture", "SourceUnavailable", "open_capture"]

Backend = Literal["opencv", "pyav"]
BACKENDS: tuple[Backend, ...] = ("opencv", "pyav")


class Capture(Protocol):
    """An open source. Not thread-safe: one reader thread owns it."""

    #: The source's own frame rate (frames per second), None when it does not say.
    native_fps: float | None
    #: Frames in a file, None for a live source or when the container does not say.
    frame_count: int | None
    #: (width, height) of the frames as the source declares them on open, None if unknown.
    frame_size: tuple[int, int] | None

    def grab(self) -> float | None:
        """Decode the next frame; its media time in seconds, None at the end or on a loss."""
        ...

    def retrieve(self) -> npt.NDArray[np.uint8]:
        """The last grabbed frame as BGR (H, W, 3) uint8."""
        ...

    def release(self) -> None:
        """Close the source and free the decoder."""
        ...


class OpenCVCapture:
    """cv2.VideoCapture with the FFmpeg backend, open and read timeouts set."""

    def __init__(self, target: str, *, timeout_s: float,
                 proxy: egress.EgressProxy | None = None) -> None:
        _opencv_options(proxy)
        ms = int(timeout_s * 1000)
        params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, ms, cv2.CAP_PROP_READ_TIMEOUT_MSEC, ms]
        self._cap = cv2.VideoCapture(target, cv2.CAP_FFMPEG, params)
        if not self._cap.isOpened():
            self._cap.release()
            raise SourceUnavailable(CANNOT_OPEN)
        fps = float(self._cap.get(cv2.CAP_PROP_FPS))
        self.native_fps = fps if np.isfinite(fps) and 0.5 < fps < 1000 else None
        count = int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT))
        self.frame_count = count if count > 0 else None
        size = (int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
                int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        self.frame_size = size if min(size) > 0 else None

    def grab(self) -> float | None:
        if not self._cap.grab():
            return None
        return float(self._cap.get(cv2.CAP_PROP_POS_MSEC)) / 1000.0

    def retrieve(self) -> npt.NDArray[np.uint8]:
        ok, frame = self._cap.retrieve()
        if not ok or frame is None:
            raise SourceUnavailable("the grabbed frame could not be converted")
        return np.ascontiguousarray(frame, dtype=np.uint8)

    def release(self) -> None:
        self._cap.release()


class PyAVCapture:
    """PyAV (libav* bindings): the container's first video stream, decoded frame by frame."""

    def __init__(self, target: str, *, timeout_s: float,
                 proxy: egress.EgressProxy | None = None) -> None:
        try:
            import av
        except ImportError as exc:
            raise SourceUnavailable("the pyav backend needs `pip install av`") from exc
        try:
            self._container: Any = av.open(target, options=decoder_options(proxy),
                                           timeout=timeout_s)
        except Exception:
            raise SourceUnavailable(CANNOT_OPEN) from None
        stream = self._container.streams.video[0] if self._container.streams.video else None
        if stream is None:
            self._container.close()
            raise SourceUnavailable("the source has no video stream")
        stream.thread_type = "AUTO"
        rate = stream.average_rate
        self.native_fps = float(rate) if rate else None
        self.frame_count = int(stream.frames) or None
        size = (int(stream.width or 0), int(stream.height or 0))
        self.frame_size = size if min(size) > 0 else None
        self._frames: Iterator[Any] = self._container.decode(stream)
        self._frame: Any = None

    def grab(self) -> float | None:
        try:
            self._frame = next(self._frames)
        except StopIteration:
            return None
        except Exception:  # av.error.* on a lost connection or a corrupt packet
            return None
        time = self._frame.time
        return float(time) if time is not None else 0.0

    def retrieve(self) -> npt.NDArray[np.uint8]:
        array: npt.NDArray[np.uint8] = self._frame.to_ndarray(format="bgr24")
        return array

    def release(self) -> None:
        self._container.close()


class _Leased:
    """A capture that gives back what its open holds (an egress lease, an RTSP relay) when
    released."""

    def __init__(self, capture: Capture, held: list[Callable[[], None]]) -> None:
        self._capture = capture
        self._held = held
        self.native_fps = capture.native_fps
        self.frame_count = capture.frame_count
        self.frame_size = capture.frame_size

    def grab(self) -> float | None:
        return self._capture.grab()

    def retrieve(self) -> npt.NDArray[np.uint8]:
        return self._capture.retrieve()

    def release(self) -> None:
        try:
            self._capture.release()
        finally:
            _give_back(self._held)


def _give_back(held: list[Callable[[], None]]) -> None:
    for release in held:
        release()


def open_capture(
    url: str, *, backend: Backend = "opencv", timeout_s: float = 5.0,
    policy: SourcePolicy = UNRESTRICTED, stop: threading.Event | None = None,
) -> Capture:
    """Open ``url`` (rtsp://, http(s)://, a file path) with ``backend``, as ``policy``
    allows (the service passes its own; the default opens any file or host).

    timeout_s bounds both opening and each read. Raises SourceUnavailable: `CANNOT_OPEN`
    whatever the reason a source cannot be opened (under a policy with
    ``steady_failures``, a network source's no sooner than ``timeout_s`` after the call,
    or once ``stop`` is set), or what the policy refuses.
    """
    if backend not in BACKENDS:
        raise ValueError(f"source backend must be one of {', '.join(BACKENDS)}, got "
                         f"{backend!r}")
    started = time.monotonic()
    try:
        return _open(url, backend, timeout_s, policy)
    except SourceRefused:
        raise
    except Exception:
        if policy.steady_failures and "://" in url:
            # As long for a closed port as for a silent host or a refused redirect.
            (stop or threading.Event()).wait(max(0.0, started + timeout_s - time.monotonic()))
        raise


def _open(url: str, backend: Backend, timeout_s: float, policy: SourcePolicy) -> Capture:
    network = "://" in url and source_kind(url) == "http"
    proxy = egress.shared() if policy.egress and network else egress.running()
    held: list[Callable[[], None]] = []
    pins = Pins(policy)  # every connection of this open: at the address its check saw
    if proxy is not None and network:
        origin = (urlsplit(url).hostname or "").lower()
        lease = proxy.lease(lambda where: policy.follows(origin, where), pins.address)
        held.append(lease.release)
    try:
        target = policy.open_target(url, timeout_s=timeout_s, pins=pins)
        if "://" in url and source_kind(url) == "rtsp" and not policy.any_redirect:
            # FFmpeg follows an RTSP redirect anywhere: check them first, then relay its
            # connection to the checked host (at its checked address) only.
            final = rtsp.preflight(policy, target, timeout_s=timeout_s, pins=pins)
            host, port = rtsp.endpoint(final)
            relay = rtsp.RtspRelay(final, timeout_s=timeout_s,
                                   address=pins.address(host, port))
            held.append(relay.close)
            target = relay.url
        kind = OpenCVCapture if backend == "opencv" else PyAVCapture
        capture: Capture = kind(target, timeout_s=timeout_s, proxy=proxy)
    except BaseException:
        _give_back(held)
        raise
    return _Leased(capture, held) if held else capture

"""Opening a source URL for decoding: OpenCV's FFmpeg backend, or PyAV.

Both decode in process with the FFmpeg libraries their wheels ship (no ``ffmpeg`` child
process to leak). A `Capture` splits reading into `grab` (demux and decode the next frame:
always done, so a live stream never lags behind in its buffers) and `retrieve` (convert the
grabbed frame to BGR: done only for frames that will be measured).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any, Literal, Protocol

import cv2
import numpy as np
import numpy.typing as npt

from app.sources.url import file_path, mask_url, source_kind

Backend = Literal["opencv", "pyav"]
BACKENDS: tuple[Backend, ...] = ("opencv", "pyav")


class SourceUnavailable(Exception):
    """The source could not be opened or read; ``str`` is safe to show (URL masked)."""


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


def _check_openable(url: str) -> str:
    if source_kind(url) == "file":
        path = file_path(url)
        if not path.is_file():
            raise SourceUnavailable(f"video file {str(path)!r} not found")
        return str(path)
    return url


class OpenCVCapture:
    """cv2.VideoCapture with the FFmpeg backend, open and read timeouts set."""

    def __init__(self, url: str, *, timeout_s: float) -> None:
        target = _check_openable(url)
        ms = int(timeout_s * 1000)
        params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, ms, cv2.CAP_PROP_READ_TIMEOUT_MSEC, ms]
        self._cap = cv2.VideoCapture(target, cv2.CAP_FFMPEG, params)
        if not self._cap.isOpened():
            self._cap.release()
            raise SourceUnavailable(f"cannot open {mask_url(url)} (OpenCV FFmpeg backend)")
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

    def __init__(self, url: str, *, timeout_s: float) -> None:
        try:
            import av
        except ImportError as exc:
            raise SourceUnavailable("the pyav backend needs `pip install av`") from exc
        target = _check_openable(url)
        options = {"rtsp_transport": "tcp"} if source_kind(url) == "rtsp" else {}
        try:
            self._container: Any = av.open(target, options=options, timeout=timeout_s)
        except Exception as exc:
            raise SourceUnavailable(f"cannot open {mask_url(url)} (PyAV): "
                                    f"{type(exc).__name__}") from exc
        stream = self._container.streams.video[0] if self._container.streams.video else None
        if stream is None:
            self._container.close()
            raise SourceUnavailable(f"{mask_url(url)} has no video stream")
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


def open_capture(url: str, *, backend: Backend = "opencv", timeout_s: float = 5.0) -> Capture:
    """Open ``url`` (rtsp://, http(s)://, a file path) with ``backend``.

    timeout_s bounds both opening and each read. Raises SourceUnavailable (URL masked).
    """
    if backend == "opencv":
        return OpenCVCapture(url, timeout_s=timeout_s)
    if backend == "pyav":
        return PyAVCapture(url, timeout_s=timeout_s)
    raise ValueError(f"source backend must be one of {', '.join(BACKENDS)}, got {backend!r}")

"""What the service holds between requests: cameras, detector sessions, counters."""

from __future__ import annotations

import asyncio
import logging
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import numpy as np

from app.api.metrics import Metrics
from app.calibration.store import load_profile
from app.core.config import Settings
from app.core.errors import CameraUnavailable, NotReady, UnknownCamera
from app.geometry.profile import CameraProfile
from app.pipeline.estimate import DetectorLike, FrameResult


class TrackerLike(Protocol):
    """Per-stream smoothing seam: fills track_id / track_height_m of each result."""

    def update(self, result: FrameResult) -> FrameResult: ...


log = logging.getLogger("mohe")

class DetectorSpec(NamedTuple):
    """One detector session: the model file and, for dynamic models, the fixed-mode size."""

    model: Path
    input_size: int | None = None


def detector_spec(profile: CameraProfile, default_model: Path) -> DetectorSpec:
    """The session a camera uses: its profile's model (or the default) and input size."""
    options = profile.detector
    model = Path(options.model) if options is not None and options.model else default_model
    return DetectorSpec(model, options.input_size if options is not None else None)


#: Builds the detector for a spec; tests swap in stand-ins (a slow one, a failing one).
DetectorLoader = Callable[[DetectorSpec, Settings], DetectorLike]

_FPS_WINDOW_S = 10.0


@dataclass
class CameraEntry:
    """One camera: its profile (or why it failed to load) and its live counters."""

    id: str
    path: Path
    profile: CameraProfile | None = None
    error: str | None = None
    detector: DetectorSpec | None = None
    model_name: str | None = None
    frames_processed: int = 0
    frames_dropped: int = 0
    latest: dict[str, Any] | None = None
    _stamps: deque[float] = field(default_factory=lambda: deque(maxlen=512))

    @property
    def status(self) -> str:
        return "ready" if self.profile is not None else "error"

    def record(self, result: dict[str, Any]) -> None:
        """Count a processed frame and keep it as the latest result."""
        now = time.monotonic()
        self.frames_processed += 1
        self.latest = result
        self._stamps.append(now)

    def fps_recent(self) -> float:
        """Frames per second over the last 10 s."""
        now = time.monotonic()
        recent = [t for t in self._stamps if now - t <= _FPS_WINDOW_S]
        if len(recent) < 2:
            return 0.0
        span = max(now - recent[0], 1e-6)
        return round(len(recent) / span, 2)


def load_cameras(folder: Path, *, strict: bool) -> dict[str, CameraEntry]:
    """Every ``*.json`` profile in ``folder``; a bad one is kept as an error entry.

    With ``strict`` the first bad profile raises instead (MOHE_STRICT=1).
    """
    if not folder.is_dir():
        raise FileNotFoundError(f"MOHE_CALIBRATIONS={str(folder)!r} is not a folder")
    cameras: dict[str, CameraEntry] = {}
    for path in sorted(folder.glob("*.json")):
        entry = CameraEntry(id=path.stem, path=path)
        try:
            entry.profile = load_profile(path)
            entry.profile.geometry()
        except Exception as exc:
            if strict:
                raise ValueError(f"camera profile {path} is invalid: {exc}") from exc
            entry.error = f"{type(exc).__name__}: {exc}"
            log.warning("camera %s disabled: %s", entry.id, entry.error)
        cameras[entry.id] = entry
    return cameras


@dataclass
class ServiceState:
    """Everything the routes read; built by the lifespan, one per app."""

    settings: Settings
    metrics: Metrics
    cameras: dict[str, CameraEntry] = field(default_factory=dict)
    detectors: dict[DetectorSpec, DetectorLike] = field(default_factory=dict)
    executor: ThreadPoolExecutor | None = None
    #: Frames decoded or in the detector at once (inference workers + 1): bounds the decoded
    #: pixels held in memory whatever the number of concurrent requests and streams.
    admission: asyncio.Semaphore = field(default_factory=lambda: asyncio.Semaphore(2))
    ready: bool = False
    default_camera: str | None = None
    tracker_factory: Callable[[CameraProfile], TrackerLike] | None = None

    def lookup(self, camera_id: str | None) -> CameraEntry:
        """The entry for ``camera_id`` (or the default camera), whatever its status; 404 else."""
        wanted = camera_id or self.default_camera
        known = ", ".join(sorted(self.cameras)) or "(none loaded)"
        if wanted is None:
            raise UnknownCamera(
                f"no camera given and no default camera; pass ?camera= one of {known}"
            )
        entry = self.cameras.get(wanted)
        if entry is None:
            shown = wanted if len(wanted) <= 64 else wanted[:64] + "…"
            raise UnknownCamera(f"unknown camera {shown!r}; known: {known}")
        return entry

    def camera(self, camera_id: str | None) -> CameraEntry:
        """The entry that serves ``camera_id``: 503 not ready or in error, 404 unknown."""
        if not self.ready:
            raise NotReady("the service is still loading profiles and detector sessions")
        entry = self.lookup(camera_id)
        if entry.profile is None:
            raise CameraUnavailable(f"camera {entry.id!r} failed to load: {entry.error}")
        return entry

    def detector_for(self, entry: CameraEntry) -> DetectorLike:
        """The shared detector session serving this camera."""
        assert entry.detector is not None
        return self.detectors[entry.detector]

    def count_result(self, entry: CameraEntry, result: FrameResult, body: dict[str, Any]) -> None:
        """Update the camera's counters and the Prometheus series for one frame."""
        entry.record(body)
        m = self.metrics
        m.frames.labels(entry.id).inc()
        for stage, ms in result.timings_ms.items():
            m.stage_seconds.labels(stage).observe(ms / 1000.0)
        assert entry.detector is not None
        m.inference_seconds.labels(str(entry.detector.model)).observe(
            result.timings_ms.get("inference", 0.0) / 1000.0
        )
        measured = np.isfinite(result.heights.height_m)
        if measured.any():
            labels = np.asarray(result.detections.labels, dtype=object)[measured]
            names, counts = np.unique(labels.astype(str), return_counts=True)
            for name, count in zip(names.tolist(), counts.tolist(), strict=True):
                m.objects.labels(entry.id, name).inc(count)

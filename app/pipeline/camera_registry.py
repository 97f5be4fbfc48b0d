"""The camera registry: the cameras served from the calibrations folder, each with its
profile (or why it failed to load), its detector session's spec and its live counters.

`CameraRegistry` loads and reloads the folder (a changed profile replaces its camera, the
counters kept; an unchanged one leaves it untouched; a file that no longer loads keeps the
last good profile running), looks cameras up by id or the default, resolves an ad-hoc
profile file or object, and holds each camera's detector session in `DetectorSessions`:
reserved within MOHE_MAX_SESSIONS before a profile is written, freed when no camera uses it.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.camera.profile import CameraProfile
from app.camera.store import load_profile
from app.core.config import Settings
from app.core.errors import CameraUnavailable, UnknownCamera, validation_detail
from app.core.metrics import Metrics
from app.pipeline.detector_sessions import (
    DetectorRefused,
    DetectorSessions,
    DetectorSpec,
    session_error,
)
from app.pipeline.plan import DetectorLike

log = logging.getLogger("mohe")

_FPS_WINDOW_S = 10.0


@dataclass
class CameraEntry:
    """One camera: its profile (or why it failed to load) and its live counters."""

    id: str
    path: Path | None
    profile: CameraProfile | None = None
    error: str | None = None
    detector: DetectorSpec | None = None
    frames_processed: int = 0
    frames_dropped: int = 0
    latest: dict[str, Any] | None = None
    #: Served from the calibrations folder (set by the registry), not an ad-hoc profile.
    registered: bool = False
    _stamps: deque[float] = field(default_factory=lambda: deque(maxlen=512))

    @property
    def status(self) -> str:
        return "ready" if self.profile is not None else "error"

    @property
    def model_name(self) -> str | None:
        """The detector model's name (its file stem)."""
        return self.detector.model.stem if self.detector is not None else None

    def record(self, body: dict[str, Any]) -> None:
        """Count a processed frame and keep its response body as the latest result."""
        self.frames_processed += 1
        self.latest = body
        self._stamps.append(time.monotonic())

    def fps_recent(self) -> float:
        """Frames per second over the last 10 s."""
        now = time.monotonic()
        recent = [t for t in self._stamps if now - t <= _FPS_WINDOW_S]
        if len(recent) < 2:
            return 0.0
        span = max(now - recent[0], 1e-6)
        return round(len(recent) / span, 2)


#: A camera as callers name it: a registered id (None: the default camera), a profile
#: file path, a profile object, or an entry already resolved.
Camera = str | Path | CameraProfile | CameraEntry | None


def _load_error(exc: Exception) -> str:
    """A profile's load failure in one line: the field and the reason, no doc links."""
    from pydantic import ValidationError

    if isinstance(exc, ValidationError):
        return validation_detail(exc)
    return f"{type(exc).__name__}: {exc}"


def load_entry(path: Path, *, strict: bool = False) -> CameraEntry:
    """One profile file as a camera entry; a bad file gives an entry in error.

    With ``strict`` a bad file raises ValueError instead (MOHE_STRICT=1).
    """
    entry = CameraEntry(id=path.stem, path=path)
    try:
        entry.profile = load_profile(path)
        entry.profile.geometry()
    except Exception as exc:
        if strict:
            raise ValueError(f"camera profile {path} is invalid: {_load_error(exc)}") from exc
        entry.error = _load_error(exc)
    return entry


@dataclass(frozen=True)
class LoadReport:
    """What a (re)load of the calibrations folder found."""

    cameras: tuple[str, ...]
    errors: dict[str, str]
    added: tuple[str, ...] = ()
    changed: tuple[str, ...] = ()
    removed: tuple[str, ...] = ()

    def summary(self) -> str:
        """E.g. ``4 cameras, 1 in error: gate: ground.mount.height_m: …``."""
        n = len(self.cameras)
        text = f"{n} camera{'s' if n != 1 else ''}"
        if self.errors:
            details = "; ".join(f"{name}: {why}" for name, why in sorted(self.errors.items()))
            text += f", {len(self.errors)} in error: {details}"
        return text


class CameraRegistry:
    """The cameras by id and the default camera; see the module docstring.

    ``cameras`` is replaced, never changed in place, by a load or reload: readers on other
    threads see the registry before or after, never half-way."""

    def __init__(self, settings: Settings, sessions: DetectorSessions, metrics: Metrics) -> None:
        self.settings = settings
        self.sessions = sessions
        self.metrics = metrics
        self.cameras: dict[str, CameraEntry] = {}
        self.default_camera: str | None = None

    def load(self) -> LoadReport:
        """Load every ``*.json`` profile of the calibrations folder and their detectors.

        Raises on a missing folder or default model (MOHE_MODEL), and on a bad profile with
        MOHE_STRICT=1, so a server refuses to start with one clear line. A profile naming a
        model of its own that does not load leaves that camera in error; the rest start.
        """
        report = self._reload(startup=True)
        wanted = self.settings.default_camera
        if wanted is not None:
            self.lookup(wanted)
            self.default_camera = wanted
        elif len(self.cameras) == 1:
            self.default_camera = next(iter(self.cameras))
        return report

    def reload(self) -> LoadReport:
        """Read the calibrations folder again: new files are added, changed ones replaced
        (counters kept), removed ones dropped; files whose profile compares equal to the
        running one leave their camera untouched. A file that no longer loads (or whose
        detector session does not) keeps the camera's previous profile running and reports
        the error; a new camera in that state is in error. Sessions no camera uses any more
        are freed.

        The slow parts (reading, validating, loading sessions) run here, on the caller's
        thread; the cameras and sessions then change in one step each, so readers on other
        threads see the registry before or after, never half-way. Call it from one writer at
        a time (the service's API serialises every write and reload)."""
        return self._reload(startup=False)

    def _reload(self, *, startup: bool) -> LoadReport:
        folder = self.settings.calibrations
        if not folder.is_dir():
            raise FileNotFoundError(f"MOHE_CALIBRATIONS={str(folder)!r} is not a folder")
        found = {p.stem: p for p in sorted(folder.glob("*.json"))}
        current = self.cameras
        cameras: dict[str, CameraEntry] = {}
        added, changed, errors = [], [], {}
        # Sessions the running cameras keep first, so a new profile cannot push them out.
        planned: set[DetectorSpec] = set()
        for camera_id in sorted(found, key=lambda c: (c not in current, c)):
            path, old = found[camera_id], current.get(camera_id)
            fresh = load_entry(path, strict=self.settings.strict)
            fresh.registered = True
            if fresh.profile is not None:
                if old is not None and old.profile == fresh.profile and old.error is None:
                    cameras[camera_id] = old  # unchanged: same entry, source, counters
                    if old.detector is not None:
                        planned.add(old.detector)
                    continue
                try:
                    fresh.detector = self.sessions.spec(fresh.profile)
                    self.sessions.check_cap(fresh.detector, planned)
                    self.sessions.session(fresh.detector)
                    planned.add(fresh.detector)
                except Exception as exc:
                    if startup and fresh.detector is not None and \
                            fresh.detector.model == self.settings.model:
                        raise  # the service's own model: nothing could be measured
                    if self.settings.strict:
                        raise ValueError(f"camera profile {path} is invalid: "
                                         f"{_load_error(exc)}") from exc
                    fresh.profile, fresh.detector = None, None
                    fresh.error = session_error(exc)
            if fresh.error is not None:
                errors[camera_id] = fresh.error
                log.warning("camera %s: %s", camera_id, fresh.error)
                if old is not None and old.profile is not None:
                    cameras[camera_id] = old  # keep serving the last good profile
                    if old.detector is not None:
                        planned.add(old.detector)
                    continue
                if old is not None and old.error == fresh.error:
                    cameras[camera_id] = old
                    continue
            if old is None:
                added.append(camera_id)
            else:
                changed.append(camera_id)
                fresh.frames_processed, fresh.frames_dropped = (
                    old.frames_processed, old.frames_dropped
                )
                fresh.latest, fresh._stamps = old.latest, old._stamps
            cameras[camera_id] = fresh
        removed = [c for c in current if c not in found]
        self._swap({c: cameras[c] for c in found})
        return LoadReport(
            cameras=tuple(found), errors=errors, added=tuple(added), changed=tuple(changed),
            removed=tuple(removed),
        )

    def _swap(self, cameras: dict[str, CameraEntry]) -> None:
        """Serve ``cameras`` from now on (one assignment) and free the sessions none uses."""
        previous, self.cameras = self.cameras, cameras
        for camera_id, entry in cameras.items():
            self.metrics.camera_up.labels(camera_id).set(1 if entry.profile is not None else 0)
        for camera_id in previous:
            if camera_id not in cameras:
                self.metrics.camera_up.remove(camera_id)
                if self.default_camera == camera_id:
                    self.default_camera = None
        self.free_sessions()

    def lookup(self, camera_id: str | None) -> CameraEntry:
        """The entry for ``camera_id`` (or the default camera), whatever its status; 404 else."""
        wanted = camera_id or self.default_camera
        known = ", ".join(sorted(self.cameras)) or "(none loaded)"
        if wanted is None:
            raise UnknownCamera(
                f"no camera given and no default camera (MOHE_DEFAULT_CAMERA); name one of {known}"
            )
        entry = self.cameras.get(wanted)
        if entry is None:
            shown = wanted if len(wanted) <= 64 else wanted[:64] + "…"
            raise UnknownCamera(f"unknown camera {shown!r}; known: {known}")
        return entry

    def serving(self, camera_id: str | None) -> CameraEntry:
        """The entry for ``camera_id`` (or the default camera) with its profile loaded:
        404 unknown, 503 in error."""
        entry = self.lookup(camera_id)
        if entry.profile is None:
            raise CameraUnavailable(f"camera {entry.id!r} failed to load: {entry.error}")
        return entry

    def resolve(self, camera: Camera) -> CameraEntry:
        """A registered camera by id (or the default), or an ad-hoc one from a profile file
        path or a profile object (not registered: no counters, no listeners)."""
        if isinstance(camera, CameraEntry):
            return camera
        if isinstance(camera, CameraProfile):
            entry = CameraEntry(id=camera.id or "adhoc", path=None, profile=camera)
        elif isinstance(camera, Path) or (
            isinstance(camera, str) and camera not in self.cameras and camera.endswith(".json")
        ):
            path = Path(camera)
            if not path.is_file():
                raise UnknownCamera(f"no camera profile file at {str(path)!r}")
            entry = load_entry(path)
            if entry.profile is None:
                raise CameraUnavailable(f"camera profile {path} is invalid: {entry.error}")
        else:
            return self.serving(camera)
        assert entry.profile is not None
        entry.detector = self.sessions.spec(entry.profile)
        return entry

    def reserve_session(self, spec: DetectorSpec, camera_id: str) -> None:
        """Check that ``camera_id`` may use ``spec`` (a model in a models folder, an input
        size within MOHE_MAX_WORK_MPX, and MOHE_MAX_SESSIONS counting the sessions the other
        cameras use) and load its session: what PUT does before it writes a profile. Raises
        DetectorRefused (422) or SessionLimit (409)."""
        self.sessions.check_model_place(spec)
        others = {e.detector for c, e in self.cameras.items()
                  if c != camera_id and e.detector is not None}
        self.sessions.check_cap(spec, others)
        if self.sessions.get(spec) is None and not spec.model.is_file():
            raise DetectorRefused(f"detector.model: no model file at {str(spec.model)!r}")
        try:
            self.sessions.session(spec)
        except Exception as exc:
            raise DetectorRefused(f"detector.model: {session_error(exc)}") from exc

    def free_sessions(self) -> list[DetectorSpec]:
        """Drop the detector sessions no registered camera uses (frames in flight keep
        theirs until they end); returns the specs freed."""
        return self.sessions.keep_only(
            {e.detector for e in self.cameras.values() if e.detector is not None})

    def detector_for(self, entry: CameraEntry) -> DetectorLike:
        """The shared detector session serving this camera. A camera replaced or removed
        since (a frame that was already on its way) gets 503 rather than loading a session
        nobody would free; an ad-hoc profile's session is loaded on first use."""
        assert entry.detector is not None, f"camera {entry.id!r} has no profile"
        detector = self.sessions.get(entry.detector)
        if detector is not None:
            return detector
        if entry.registered and self.cameras.get(entry.id) is not entry:
            raise CameraUnavailable(f"camera {entry.id!r} was changed or removed meanwhile; "
                                    "send the frame again")
        return self.sessions.session(entry.detector)

    def is_current(self, entry: CameraEntry) -> bool:
        """Whether ``entry`` is the registered camera of its id now (not an ad-hoc profile,
        not replaced or removed since)."""
        return self.cameras.get(entry.id) is entry

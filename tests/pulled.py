"""Helpers for tests of pulled sources: a camera profile with a source, waiting on a
source's status, and counting the source reader threads."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
from scenes import scene_profile

from app.camera.profile import CameraProfile, SourceOptions
from app.camera.store import save_profile


def with_source(calibrations: Path, camera: str, url: str, *,
                profile: CameraProfile | None = None, **options: Any) -> None:
    """Write ``camera``: the scene camera (or ``profile``) pulling ``url`` (SourceOptions
    ``options``)."""
    profile = (profile or scene_profile()).model_copy(
        update={"id": camera, "source": SourceOptions(url=url, **options).model_dump()}
    )
    save_profile(profile, calibrations / f"{camera}.json")


def until(http: httpx.Client, camera: str, test: Callable[[dict[str, Any]], bool],
          timeout_s: float = 60.0) -> dict[str, Any]:
    """``GET /cameras/{camera}`` once its source status passes ``test``."""
    deadline = time.monotonic() + timeout_s
    while True:
        body: dict[str, Any] = http.get(f"/cameras/{camera}").json()
        if body.get("source") and test(body["source"]):
            return body
        assert time.monotonic() < deadline, f"source never got there: {body.get('source')}"
        time.sleep(0.1)


def source_threads() -> int:
    """The source reader threads running in this process."""
    return sum(t.name.startswith("mohe-source") for t in threading.enumerate())

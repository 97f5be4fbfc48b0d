"""A removed camera takes everything it owned with it: its source's reader and relay
threads, its track history, its kept frame, its metric series and every entry keyed by its
id in the service's state, so that cameras added and deleted over and over hold nothing.
A real MJPEG camera, the real detector, the real service on uvicorn."""

from __future__ import annotations

import functools
import gc
import threading
import types
from collections import deque
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import httpx
from fastapi import FastAPI
from mjpeg import MjpegServer
from pulled import source_threads, until
from scenes import encode, render_person, scene_profile
from support import live_server

from app.camera.profile import SourceOptions
from app.pipeline.service import CameraEntry

#: The pulled cameras: the scene camera at 640×360 (what they leave behind is under test, not
#: what they measure; a quarter of the pixels to decode and detect).
SMALL = scene_profile(scale=0.5)


def _body(camera: str, url: str) -> dict[str, Any]:
    profile = SMALL.model_copy(
        update={"id": camera, "source": SourceOptions(url=url, fps=4).model_dump()})
    body: dict[str, Any] = profile.model_dump(mode="json")
    return body


def _children(obj: object) -> Iterable[tuple[str, object]]:
    """What ``obj`` holds, as (how, value): a container's items, an object of the service's
    own attributes, what a function or method closes over."""
    if isinstance(obj, dict):
        for key, value in list(obj.items()):
            yield f"[{key!r}] (key)", key
            yield f"[{key!r}]", value
    elif isinstance(obj, (list, tuple, set, frozenset, deque)):
        for i, item in enumerate(list(obj)):
            yield f"[{i}]", item
    elif isinstance(obj, functools.partial):
        yield ".func", obj.func
        yield ".args", obj.args
        yield ".keywords", obj.keywords
    elif isinstance(obj, types.MethodType):
        yield ".__self__", obj.__self__
    elif isinstance(obj, types.FunctionType):
        for cell in obj.__closure__ or ():
            with_content = getattr(cell, "cell_contents", None)
            yield f".<{obj.__qualname__}>", with_content
    elif type(obj).__module__.startswith("app."):
        fields = getattr(obj, "__dict__", None)
        if fields is None:
            fields = {name: getattr(obj, name, None) for name in getattr(obj, "__slots__", ())}
        for name, value in list(fields.items()):
            yield f".{name}", value


def _mentions(roots: dict[str, object], ids: set[str]) -> list[str]:
    """Where anything reachable from ``roots`` (through the service's objects, containers
    and closures) still names one of ``ids``."""
    found: list[str] = []
    seen: set[int] = set()
    stack: list[tuple[str, object]] = list(roots.items())
    while stack:
        path, obj = stack.pop()
        if isinstance(obj, str):
            if obj in ids:
                found.append(path)
            continue
        if id(obj) in seen or isinstance(obj, (int, float, bytes, type, types.ModuleType)):
            continue
        seen.add(id(obj))
        if isinstance(obj, CameraEntry) and obj.id in ids:
            found.append(f"{path} (the camera's entry)")
            continue
        stack.extend((path + how, child) for how, child in _children(obj))
    return found


def test_deleted_cameras_with_sources_leave_nothing_of_theirs_behind(
    calibrations: Path, app_for: Callable[..., FastAPI]
) -> None:
    ids = [f"pull-{k}" for k in range(4)]
    frame = encode(render_person(SMALL, distance_m=7.0, height_m=1.75))
    with MjpegServer([frame], fps=10) as camera:
        app = app_for()
        with live_server(app) as url, httpx.Client(base_url=url, timeout=60) as http:
            for round_ in range(2):  # the same ids again: nothing of the first life stays
                for k, camera_id in enumerate(ids):
                    put = http.put(f"/cameras/{camera_id}",
                                   json=_body(camera_id, f"{camera.url}?k={k}&r={round_}"))
                    assert put.status_code in (200, 201), put.text
                for camera_id in ids:  # each measured frames: history, series, kept frame
                    until(http, camera_id, lambda s: s["frames_measured"] > 1)
                    assert http.get(f"/cameras/{camera_id}/frame.jpg").status_code == 200
                metrics = http.get("/metrics").text
                assert all(f'camera="{c}"' in metrics for c in ids)
                for camera_id in ids:
                    assert http.delete(f"/cameras/{camera_id}").status_code == 204

                assert source_threads() == 0
                assert not [t.name for t in threading.enumerate()
                            if t.name.startswith("mohe-rtsp-relay")]
                metrics = http.get("/metrics").text
                assert [line for line in metrics.splitlines()
                        if any(f'camera="{c}"' in line for c in ids)] == []
                state = app.state
                roots = {"service": state.mohe, "runtime": state.runtime,
                         "frames": state.frames, "calibrations": state.calibrations}
                assert _mentions(roots, set(ids)) == []
                gc.collect()
                alive = [o.id for o in gc.get_objects()
                         if isinstance(o, CameraEntry) and o.id in ids]
                assert alive == []
                assert http.get(f"/cameras/{ids[0]}/frame.jpg").status_code == 404

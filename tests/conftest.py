"""Fixtures shared by the service tests: the real detector, apps, a live uvicorn."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest
import uvicorn
from fastapi import FastAPI
from fastapi.testclient import TestClient
from scenes import scene_profile

from app.api.app import create_app
from app.core.config import Settings
from app.detection.detector import Detector
from app.detection.provision import DEFAULT_MODEL_PATH
from app.pipeline.estimate import DetectorLike

REPO = Path(__file__).resolve().parents[1]
KITTI = REPO.parent / "shared" / "data" / "kitti"


@pytest.fixture(scope="session")
def detector() -> Detector:
    """The embedded NanoDet-m, provisioned by `make model` before the tests run."""
    return Detector.from_path(REPO / DEFAULT_MODEL_PATH)


@pytest.fixture
def calibrations(tmp_path: Path) -> Path:
    """A profiles folder: the synthetic scene camera and the shipped paper camera 00."""
    folder = tmp_path / "calibrations"
    folder.mkdir()
    scene_profile().save(folder / "scene.json")
    (folder / "mohe-paper-00.json").write_bytes(
        (REPO / "calibrations" / "mohe-paper-00.json").read_bytes()
    )
    return folder


def make_settings(calibrations: Path, **overrides: Any) -> Settings:
    """Settings for a test app: no environment involved."""
    values: dict[str, Any] = {
        "calibrations": calibrations, "model": REPO / DEFAULT_MODEL_PATH,
        "default_camera": "scene", **overrides,
    }
    return Settings(_env_file=None, **values)


Loader = Callable[[Path, Settings], DetectorLike]


def wait_ready(client: TestClient | httpx.Client, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while client.get("/readyz").status_code != 200:
        assert time.monotonic() < deadline, "service never became ready"
        time.sleep(0.05)


@contextmanager
def serving(app: FastAPI) -> Iterator[TestClient]:
    """An in-process client of a ready app."""
    with TestClient(app, raise_server_exceptions=False) as client:
        wait_ready(client)
        yield client


@pytest.fixture
def app_for(
    calibrations: Path, detector: Detector
) -> Callable[..., FastAPI]:
    """Build an app on the test calibrations sharing the one real detector session."""

    def build(loader: Loader | None = None, **overrides: Any) -> FastAPI:
        return create_app(
            make_settings(calibrations, **overrides),
            loader=loader or (lambda path, settings: detector),
        )

    return build


@pytest.fixture
def client(app_for: Callable[..., FastAPI]) -> Iterator[TestClient]:
    with serving(app_for()) as c:
        yield c


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


@contextmanager
def live_server(app: FastAPI, **config: Any) -> Iterator[str]:
    """Run ``app`` under a real uvicorn on a free loopback port; yields the base URL."""
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(
        app, host="127.0.0.1", port=port, log_level="warning", lifespan="on", **config
    ))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while not server.started:
            assert thread.is_alive(), "uvicorn exited during startup"
            assert time.monotonic() < deadline, "uvicorn did not start"
            time.sleep(0.05)
        with httpx.Client(base_url=url) as http:
            wait_ready(http)
        yield url
    finally:
        server.should_exit = True
        thread.join(timeout=10)

"""Fixtures shared by the service tests: the real detector and apps built on it."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from scenes import astronaut_bgr, encode, render_person, scene_profile
from support import REPO, live_server, make_settings, serving

from app.api.app import create_app
from app.camera.store import save_profile
from app.core.config import Settings
from app.core.paths import DEFAULT_MODEL_PATH
from app.detection.detector import Detector
from app.models.provision import ensure_default_model
from app.pipeline.estimate import DetectorLike
from app.pipeline.service import DetectorSpec

Loader = Callable[[DetectorSpec, Settings], DetectorLike]


@pytest.fixture(scope="session")
def nanodet_path() -> Path:
    """The embedded model; provisioned here only when a bare `pytest` runs before `make model`."""
    return ensure_default_model(REPO / DEFAULT_MODEL_PATH)


@pytest.fixture(scope="session")
def detector(nanodet_path: Path) -> Detector:
    """The embedded NanoDet-m: one ONNX Runtime session shared by every test."""
    return Detector.from_path(nanodet_path)


@pytest.fixture(scope="session")
def astronaut() -> npt.NDArray[np.uint8]:
    """scikit-image's bundled public-domain NASA photo (512×512), BGR like cv2.imdecode."""
    return astronaut_bgr()


@pytest.fixture
def calibrations(tmp_path: Path) -> Path:
    """A profiles folder: the synthetic scene camera and the shipped paper camera 00."""
    folder = tmp_path / "calibrations"
    folder.mkdir()
    save_profile(scene_profile(), folder / "scene.json")
    (folder / "mohe-paper-00.json").write_bytes(
        (REPO / "calibrations" / "mohe-paper-00.json").read_bytes()
    )
    return folder


@pytest.fixture
def app_for(calibrations: Path, detector: Detector) -> Callable[..., FastAPI]:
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


@pytest.fixture
def url(app_for: Callable[..., FastAPI]) -> Iterator[str]:
    """The base URL of a real uvicorn server on loopback running the default test app."""
    with live_server(app_for()) as base:
        yield base


@pytest.fixture(scope="session")
def frame_jpeg() -> bytes:
    """A JPEG of the scene camera with a 1.75 m person 7 m ahead."""
    data: bytes = encode(render_person(scene_profile(), distance_m=7.0, height_m=1.75))
    return data

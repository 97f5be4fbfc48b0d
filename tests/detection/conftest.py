"""Shared fixtures: the embedded NanoDet model (provisioned by `make test` first) and photos."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt
import pytest

from app.detection.detector import Detector
from app.detection.provision import DEFAULT_MODEL_PATH, ensure_default_model


@pytest.fixture(scope="session")
def nanodet_path() -> Path:
    """The embedded model; provisioned here only when a bare `pytest` runs before `make model`."""
    return ensure_default_model(DEFAULT_MODEL_PATH)


@pytest.fixture(scope="session")
def nanodet(nanodet_path: Path) -> Detector:
    return Detector.from_path(nanodet_path, intra_op_threads=2)


@pytest.fixture(scope="session")
def astronaut_bgr() -> npt.NDArray[np.uint8]:
    """scikit-image's bundled public-domain NASA photo (512x512), as BGR like cv2.imdecode."""
    skimage_data = pytest.importorskip("skimage.data")
    rgb = skimage_data.astronaut()
    return np.ascontiguousarray(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))

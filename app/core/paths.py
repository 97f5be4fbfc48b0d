"""The model catalogue: where each model the service can load lives, relative to MOHE_HOME.

One place names them, for the runtime (settings, the detector loader, the pose model) and
for the build tools that write them (``app.models``).
"""

from __future__ import annotations

import os
from pathlib import Path

#: Every model lives in its own folder under this one: ``models/NAME/NAME.onnx``.
MODELS_DIR = Path("models")
#: NanoDet-m, fp32, converted from the npm package by ``mohe models fetch``.
DEFAULT_MODEL_PATH = MODELS_DIR / "nanodet-m" / "nanodet-m.onnx"
#: The INT8 copy of it that the service serves by default.
INT8_MODEL_PATH = MODELS_DIR / "nanodet-m" / "nanodet-m-int8.onnx"
#: MoveNet SinglePose Lightning, for ``people=keypoints``.
POSE_MODEL = "movenet-lightning"


def package_model_path(name: str, models_dir: Path = MODELS_DIR) -> Path:
    """Where ``mohe models fetch`` writes a package model: ``models/NAME/NAME.onnx``."""
    return models_dir / name / f"{name}.onnx"


def resolve_model(model: str | Path, models_dir: Path = MODELS_DIR) -> Path:
    """A model given by name (``centernet``, ``nanodet-m``, …) or path -> its ONNX path.

    A bare name without suffix or folder is looked up as ``models/NAME/NAME.onnx``; anything
    else is taken as a path.
    """
    text = str(model)
    if "/" not in text and os.sep not in text and not text.endswith(".onnx"):
        return package_model_path(text, models_dir)
    return Path(model)

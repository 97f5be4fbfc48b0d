"""Intrinsics written by other tools: OpenCV FileStorage (YAML/XML) and ROS camera_info YAML."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from app.calibration.errors import CalibrationError
from app.core.types import F64
from app.geometry.camera import DistortionModel


@dataclass(frozen=True, eq=False)
class ImportedIntrinsics:
    """K (3, 3) px, the lens model and its coefficients, and the image size when given."""

    K: F64
    distortion_model: DistortionModel
    coefficients: F64
    image_size: tuple[int, int] | None


def _plumb_bob(coefficients: F64, source: Path) -> F64:
    """OpenCV's 4, 5, 8, 12 or 14 coefficients -> the 5 of plumb_bob; refuses a rational or
    thin-prism model that actually uses its extra terms."""
    c = np.asarray(coefficients, dtype=np.float64).reshape(-1)
    if len(c) == 4:
        return np.append(c, 0.0)
    if len(c) >= 5 and np.all(c[5:] == 0):
        return c[:5].copy()
    raise CalibrationError(
        f"{source}: {len(c)} distortion coefficients {c.tolist()}; only plumb_bob "
        "(k1 k2 p1 p2 [k3]) and fisheye (k1..k4) are supported"
    )


def read_opencv_storage(path: str | Path) -> ImportedIntrinsics:
    """``camera_matrix`` and ``distortion_coefficients`` (and image_width / image_height
    where present) from an OpenCV FileStorage YAML or XML file."""
    p = Path(path)
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    if not fs.isOpened():
        raise CalibrationError(f"{p}: OpenCV cannot read this file")
    try:
        K = fs.getNode("camera_matrix").mat()
        dist = fs.getNode("distortion_coefficients").mat()
        model_node = fs.getNode("distortion_model")
        model_name = model_node.string() if not model_node.empty() else ""
        w_node, h_node = fs.getNode("image_width"), fs.getNode("image_height")
        size = None
        if not w_node.empty() and not h_node.empty():
            size = (int(w_node.real()), int(h_node.real()))
    finally:
        fs.release()
    if K is None or np.asarray(K).shape != (3, 3):
        raise CalibrationError(f"{p}: no 3x3 'camera_matrix' node")
    coeffs = np.zeros(0) if dist is None else np.asarray(dist, dtype=np.float64).reshape(-1)
    return _imported(np.asarray(K, dtype=np.float64), model_name, coeffs, size, p)


def read_ros_camera_info(path: str | Path) -> ImportedIntrinsics:
    """A ROS camera_info YAML: the calibration file form (camera_matrix: {data: [...]}) or
    the message form (K / k and D / d lists)."""
    p = Path(path)
    data = yaml.safe_load(p.read_text(encoding="utf-8"))
    if not isinstance(data, dict):
        raise CalibrationError(f"{p}: not a camera_info YAML mapping")

    def values(*keys: str) -> list[float] | None:
        for key in keys:
            if key in data:
                node: Any = data[key]
                return [float(v) for v in (node["data"] if isinstance(node, dict) else node)]
        return None

    k = values("camera_matrix", "K", "k")
    if k is None or len(k) != 9:
        raise CalibrationError(f"{p}: needs a 9-value camera_matrix (or K)")
    d = values("distortion_coefficients", "D", "d") or []
    width = data.get("image_width", data.get("width"))
    height = data.get("image_height", data.get("height"))
    size = (int(width), int(height)) if width and height else None
    model = str(data.get("distortion_model", "plumb_bob" if d else ""))
    return _imported(np.array(k).reshape(3, 3), model, np.array(d, dtype=np.float64), size, p)


def _imported(
    K: F64, model_name: str, coeffs: F64, size: tuple[int, int] | None, source: Path
) -> ImportedIntrinsics:
    name = model_name.strip().lower()
    model: DistortionModel
    if name in ("fisheye", "equidistant"):
        if len(coeffs) != 4:
            raise CalibrationError(f"{source}: fisheye needs 4 coefficients, got {len(coeffs)}")
        model = "fisheye"
    elif len(coeffs) == 0 or not np.any(coeffs):
        model, coeffs = "none", np.zeros(0)
    elif name in ("", "plumb_bob", "radtan", "rational_polynomial"):
        model, coeffs = "plumb_bob", _plumb_bob(coeffs, source)
    else:
        raise CalibrationError(f"{source}: distortion model {model_name!r} is not supported")
    return ImportedIntrinsics(K=K, distortion_model=model, coefficients=coeffs, image_size=size)


def read_intrinsics(path: str | Path) -> ImportedIntrinsics:
    """Either format, told apart by content: OpenCV writes XML, or YAML whose matrices carry
    the ``!!opencv-matrix`` tag (and, before OpenCV 4.x, a ``%YAML:1.0`` header)."""
    p = Path(path)
    text = p.read_text(encoding="utf-8", errors="replace")
    opencv = text.lstrip().startswith(("<", "%YAML:")) or "!!opencv-matrix" in text
    if opencv or p.suffix.lower() == ".xml":
        return read_opencv_storage(p)
    return read_ros_camera_info(p)

"""The one code path from a frame to heights, shared by /estimate, /stream, the CLI and eval."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np
import numpy.typing as npt

from app.core.errors import InferenceFailed, InvalidOption, MoheError
from app.detection.types import Detections

if TYPE_CHECKING:
    from app.detection.detector import DetectorOutput
    from app.geometry.henet import HeightEstimates, MethodChoice
    from app.geometry.profile import CameraProfile

METHODS = ("auto", "mohe", "vertical")
INPUT_MODES = ("fixed", "native", "tiles")


class DetectorLike(Protocol):
    """What the pipeline needs of a detector (app.detection.detector.Detector is one)."""

    @property
    def class_names(self) -> tuple[str, ...]: ...

    def detect(
        self, image_bgr: npt.NDArray[np.uint8], *, input_mode: str | None = None,
        conf: float | None = None,
    ) -> DetectorOutput: ...


@dataclass(frozen=True)
class EstimateOptions:
    """Per-request options; None falls back to the camera profile's value."""

    conf: float | None = None
    classes: tuple[str, ...] | None = None
    method: MethodChoice = "auto"
    input_mode: str | None = None
    sigma_px: float | None = None

    def __post_init__(self) -> None:
        if self.conf is not None and not (0.0 <= self.conf <= 1.0):
            raise InvalidOption(f"conf must lie in [0, 1], got {self.conf}")
        if self.method not in METHODS:
            raise InvalidOption(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if self.input_mode is not None and self.input_mode not in INPUT_MODES:
            raise InvalidOption(
                f"input_mode must be one of {', '.join(INPUT_MODES)}, got {self.input_mode!r}"
            )
        if self.sigma_px is not None and not (self.sigma_px > 0 and np.isfinite(self.sigma_px)):
            raise InvalidOption(f"sigma_px must be a positive number, got {self.sigma_px}")


@dataclass(frozen=True)
class FrameResult:
    """Heights of one frame; ``detections`` and ``heights`` are index-aligned (N boxes)."""

    camera: str
    width: int
    height: int
    detections: Detections
    heights: HeightEstimates
    method: str
    timings_ms: dict[str, float] = field(default_factory=dict)
    track_id: npt.NDArray[np.int64] | None = None
    track_height_m: npt.NDArray[np.float64] | None = None


def resolve_classes(
    wanted: Sequence[str] | None, class_names: Sequence[str]
) -> npt.NDArray[np.int64] | None:
    """Class ids for the wanted names (None = every class); InvalidOption names unknown ones."""
    if wanted is None:
        return None
    index = {name: i for i, name in enumerate(class_names)}
    unknown = [name for name in wanted if name not in index]
    if unknown:
        raise InvalidOption(
            f"unknown class {', '.join(map(repr, unknown))}; the model knows "
            f"{len(class_names)} classes, e.g. {', '.join(class_names[:5])}"
        )
    return np.array([index[name] for name in wanted], dtype=np.int64)


def measure(
    detections: Detections,
    profile: CameraProfile,
    options: EstimateOptions,
    *,
    width: int,
    height: int,
    timings_ms: dict[str, float] | None = None,
) -> FrameResult:
    """Filter boxes by class and confidence, then measure their heights with HE-Net.

    detections: boxes in pixels of a ``width`` × ``height`` frame of this camera; a frame
    of another size with the profile's aspect ratio uses the camera's scaled geometry.
    """
    from app.geometry.henet import estimate_heights

    timings = dict(timings_ms or {})
    start = time.perf_counter()
    conf = profile.confidence if options.conf is None else options.conf
    wanted = options.classes if options.classes is not None else profile.classes
    keep = detections.confidence >= conf
    class_ids = resolve_classes(wanted, detections.class_names)
    if class_ids is not None:
        keep &= np.isin(detections.class_id, class_ids)
    kept = detections[keep]
    geometry = profile.geometry()
    if (width, height) != tuple(profile.image_size):
        try:
            geometry = geometry.scaled_to(width, height)
        except ValueError as exc:
            raise InvalidOption(f"frame size does not fit camera {profile.id!r}: {exc}") from exc
    sigma = options.sigma_px if options.sigma_px is not None else profile.sigma_px
    heights = estimate_heights(kept.xyxy, geometry, method=options.method, sigma_px=sigma)
    timings["geometry"] = (time.perf_counter() - start) * 1000.0
    timings["total"] = sum(v for k, v in timings.items() if k != "total")
    return FrameResult(
        camera=profile.id,
        width=width,
        height=height,
        detections=kept,
        heights=heights,
        method=heights.method,
        timings_ms=timings,
    )


def estimate_frame(
    image_bgr: npt.NDArray[np.uint8],
    profile: CameraProfile,
    detector: DetectorLike,
    options: EstimateOptions,
    *,
    decode_ms: float = 0.0,
) -> FrameResult:
    """Detect objects in a BGR frame (H, W, 3) uint8 and measure their heights."""
    conf = profile.confidence if options.conf is None else options.conf
    input_mode = options.input_mode
    if input_mode is None and profile.detector is not None:
        input_mode = profile.detector.input_mode
    start = time.perf_counter()
    try:
        output = detector.detect(image_bgr, input_mode=input_mode, conf=conf)
    except MoheError:
        raise
    except ValueError as exc:  # the detector refuses an option (e.g. native on a fixed-size model)
        raise InvalidOption(str(exc)) from exc
    except Exception as exc:  # an ONNX Runtime failure must not take the service down
        detail = f"detector failed on this frame: {type(exc).__name__}: {exc}"
        raise InferenceFailed(detail) from exc
    timings = {"decode": decode_ms, **output.timings_ms}
    result = measure(
        output.detections, profile, options,
        width=int(image_bgr.shape[1]), height=int(image_bgr.shape[0]), timings_ms=timings,
    )
    result.timings_ms["total"] = decode_ms + (time.perf_counter() - start) * 1000.0
    return result


def estimate_bytes(
    data: bytes,
    profile: CameraProfile,
    detector: DetectorLike,
    options: EstimateOptions,
    *,
    max_pixels: int,
) -> tuple[npt.NDArray[np.uint8], FrameResult]:
    """Decode an encoded image (size checked from its header) and measure it.

    Returns the decoded BGR frame (H, W, 3) uint8 and its result.
    """
    from app.pipeline.decode import decode_timed

    frame, decode_ms = decode_timed(data, max_pixels=max_pixels)
    return frame.bgr, estimate_frame(frame.bgr, profile, detector, options, decode_ms=decode_ms)

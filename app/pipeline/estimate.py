"""The one code path from a frame to heights, shared by /estimate, /stream, the CLI and eval."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Protocol

import numpy as np
import numpy.typing as npt

from app.core.errors import InferenceFailed, InvalidOption, MoheError
from app.detection.types import Detections

if TYPE_CHECKING:
    from app.detection.detector import DetectorOutput, InputPlan
    from app.geometry.camera import CameraGeometry
    from app.geometry.henet import HeightEstimates
    from app.geometry.profile import CameraProfile
    from app.pipeline.options import EstimateOptions

class DetectorLike(Protocol):
    """What the pipeline needs of a detector (app.detection.detector.Detector is one)."""

    @property
    def class_names(self) -> tuple[str, ...]: ...

    def detect(
        self, image_bgr: npt.NDArray[np.uint8], *, input_mode: str | None = None,
        conf: float | None = None,
    ) -> DetectorOutput: ...

    def plan(self, width: int, height: int, input_mode: str | None = None) -> InputPlan: ...


@dataclass(frozen=True)
class FrameResult:
    """Heights of one frame; ``detections`` and ``heights`` are index-aligned (N boxes).

    geometry: the camera geometry the heights were measured with, scaled to this frame's
    ``width`` × ``height`` (so its ROI is the one ``heights.in_roi`` was decided with).
    image_bgr: the decoded frame (H, W, 3) uint8 when the pipeline decoded it, for drawing.
    """

    camera: str
    width: int
    height: int
    detections: Detections
    heights: HeightEstimates
    method: str
    geometry: CameraGeometry
    timings_ms: dict[str, float] = field(default_factory=dict)
    track_id: npt.NDArray[np.int64] | None = None
    track_height_m: npt.NDArray[np.float64] | None = None
    image_bgr: npt.NDArray[np.uint8] | None = field(default=None, repr=False)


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


def check_options(
    options: EstimateOptions, profile: CameraProfile, class_names: Sequence[str]
) -> npt.NDArray[np.int64] | None:
    """Refuse options this camera cannot serve (InvalidOption, 422), before any work.

    Returns the class ids to keep (None = every class), from the options or the profile.
    """
    if options.method == "vertical" and profile.geometry().pose is None:
        raise InvalidOption(
            f"method 'vertical': allowed auto, mohe; camera {profile.id!r} has a "
            f"{profile.ground.kind} ground (no rigid pose, which vertical needs)"
        )
    wanted = options.classes if options.classes is not None else profile.classes
    return resolve_classes(wanted, class_names)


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
    class_ids = check_options(options, profile, detections.class_names)
    conf = profile.confidence if options.conf is None else options.conf
    keep = detections.confidence >= conf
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
    return FrameResult(
        camera=profile.id,
        width=width,
        height=height,
        detections=kept,
        heights=heights,
        method=heights.method,
        geometry=geometry,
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
    return replace(result, image_bgr=image_bgr)

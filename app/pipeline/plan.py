"""The frame plan: what one frame will run, decided once, before any pixel is decoded.

Two steps, each done once per frame (and each the only place its rule is written):

* `frame_options`: the options a frame of one camera runs with. Each is the request's,
  else the camera profile's, else the service default; a request the camera cannot serve
  (an unknown class, ``vertical`` without a rigid pose) is refused here (InvalidOption).
* `plan_frame`: for a frame of a given size, the camera's geometry at that size (refused
  when the aspect ratio is not the camera's), the guided band and zoom regions, the
  detector's `InputPlan` and the size a JPEG may be decoded down to.

Admission checks the plan against the limits; decoding, the detector's pre-processing, the
measurement and the pose step take it as it is.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
import numpy.typing as npt

from app.core.errors import InvalidOption
from app.core.types import I64
from app.detection.letterbox import fit_size

if TYPE_CHECKING:
    from collections.abc import Sequence

    from app.camera.profile import CameraProfile
    from app.core.names import MethodChoice, PeopleChoice
    from app.detection.detector import (
        DetectorOutput,
        InferenceOutputs,
        InputPlan,
        ModelInfo,
        PreparedFrame,
    )
    from app.geometry.camera import CameraGeometry
    from app.pipeline.options import EstimateOptions
    from app.pipeline.plausibility import PlausibilityRules

#: The input mode when neither the request nor the camera's profile names one.
DEFAULT_INPUT_MODE = "guided"


class DetectorLike(Protocol):
    """What the pipeline needs of a detector (app.detection.detector.Detector is one)."""

    @property
    def class_names(self) -> tuple[str, ...]: ...

    @property
    def info(self) -> ModelInfo: ...

    def detect(
        self, image_bgr: npt.NDArray[np.uint8], *, input_mode: str | None = None,
        conf: float | None = None, regions: npt.ArrayLike | None = None,
        zoom_regions: npt.ArrayLike | None = None,
    ) -> DetectorOutput: ...

    def prepare(
        self, image_bgr: npt.NDArray[np.uint8], *, input_mode: str | None = None,
        conf: float | None = None, regions: npt.ArrayLike | None = None,
        zoom_regions: npt.ArrayLike | None = None,
        plan: InputPlan | None = None,
    ) -> PreparedFrame: ...

    def infer(self, job: PreparedFrame, *, shared: bool = False) -> InferenceOutputs: ...

    def finish(self, job: PreparedFrame, outputs: InferenceOutputs) -> DetectorOutput: ...

    def plan(
        self, width: int, height: int, input_mode: str | None = None,
        regions: npt.ArrayLike | None = None, zoom_regions: npt.ArrayLike | None = None,
    ) -> InputPlan: ...


@dataclass(frozen=True, eq=False)
class FrameOptions:
    """The options a frame of ``profile`` runs with, each one settled: the request's
    value, else the profile's, else the service default (`frame_options`).

    classes: the class names measured (None: every class); class_ids: their ids among the
    detector's ``class_names``; rules: the plausibility rules for those classes.
    """

    profile: CameraProfile
    request: EstimateOptions
    class_names: tuple[str, ...]
    conf: float
    classes: tuple[str, ...] | None
    class_ids: I64 | None
    method: MethodChoice
    sigma_px: float | None
    people: PeopleChoice
    input_mode: str
    include_implausible: bool
    rules: PlausibilityRules

    def serves(self, profile: CameraProfile, class_names: Sequence[str]) -> bool:
        """Whether these options were settled for this very profile and detector classes."""
        return self.profile is profile and tuple(class_names) == self.class_names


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


def frame_options(
    profile: CameraProfile, options: EstimateOptions, class_names: Sequence[str]
) -> FrameOptions:
    """The request ``options`` settled against the camera's profile and the detector's
    classes; InvalidOption (422) for what this camera cannot serve, before any work."""
    from app.pipeline.plausibility import rules_for

    if options.method == "vertical" and profile.geometry().pose is None:
        raise InvalidOption(
            f"method 'vertical': allowed auto, mohe; camera {profile.id!r} has a "
            f"{profile.ground.kind} ground (no rigid pose, which vertical needs)"
        )
    named = options.classes if options.classes is not None else profile.classes
    classes = tuple(named) if named is not None else None
    detector = profile.detector
    return FrameOptions(
        profile=profile,
        request=options,
        class_names=tuple(class_names),
        conf=profile.confidence if options.conf is None else options.conf,
        classes=classes,
        class_ids=resolve_classes(classes, class_names),
        method=options.method,
        sigma_px=options.sigma_px if options.sigma_px is not None else profile.sigma_px,
        people=options.people,
        input_mode=(options.input_mode or (detector.input_mode if detector else None)
                    or DEFAULT_INPUT_MODE),
        include_implausible=options.include_implausible,
        rules=rules_for(profile, classes),
    )


@dataclass(frozen=True, eq=False)
class FramePlan:
    """One frame's plan: its settled options, its size and the camera's geometry at that
    size, the guided regions, the detector input and the decode size.

    width, height: the frame as stored, px. regions: (R, 4) frame px guided runs at
    native resolution, zoom: (Z, 5) frame px and zoom factor it runs upscaled (None:
    none, or another mode). reduce_to: (w, h) px a JPEG need be decoded at (None: whole).
    """

    options: FrameOptions
    width: int
    height: int
    geometry: CameraGeometry
    input: InputPlan
    regions: I64 | None = None
    zoom: I64 | None = None
    reduce_to: tuple[int, int] | None = None

    @property
    def profile(self) -> CameraProfile:
        return self.options.profile

    @property
    def mode(self) -> str:
        return self.options.input_mode


def fit_geometry(profile: CameraProfile, width: int, height: int) -> CameraGeometry:
    """The camera's geometry for a ``width`` × ``height`` frame (scaled from the profile's
    image size); InvalidOption when the aspect ratio is not the camera's."""
    geometry = profile.geometry()
    if (width, height) == tuple(profile.image_size):
        return geometry
    try:
        return geometry.scaled_to(width, height)
    except ValueError as exc:
        raise InvalidOption(f"frame size does not fit camera {profile.id!r}: {exc}") from exc


def plan_frame(
    options: FrameOptions, detector: DetectorLike, width: int, height: int, *,
    reducible: bool = False, max_work_px: int | None = None,
) -> FramePlan:
    """The plan of a ``width`` × ``height`` frame. ``reducible``: nothing but the detector
    looks at the decoded pixels (no drawing, no pose crops), so a fixed-mode JPEG may be
    decoded at reduced size. ``max_work_px``: the detector input pixels a frame may cost
    (the service's limit; default MOHE_MAX_WORK_MPX), which the guided zoom stays within.
    InvalidOption for a frame size that does not fit the camera or a mode this detector
    cannot run."""
    profile = options.profile
    geometry = fit_geometry(profile, width, height)
    mode = options.input_mode
    regions = zoom = None
    if mode == "guided":
        regions = camera_regions(profile, detector, width, height)
        zoom = camera_zoom_regions(profile, detector, options.classes, width, height,
                                   max_work_px=max_work_px)
    try:
        if zoom is None:  # as every detector takes it
            planned = detector.plan(width, height, mode, regions)
        else:
            planned = detector.plan(width, height, mode, regions, zoom)
    except ValueError as exc:
        raise InvalidOption(str(exc)) from exc
    reduce_to = None
    if reducible and mode == "fixed":
        size = fit_size(width, height, planned.width_px, planned.height_px)
        reduce_to = None if size[0] >= width or size[1] >= height else size
    return FramePlan(options, width, height, geometry, planned, regions, zoom, reduce_to)


def plan_image(
    image_bgr: npt.NDArray[np.uint8], profile: CameraProfile, detector: DetectorLike,
    options: EstimateOptions,
) -> FramePlan:
    """The plan of a decoded frame (H, W, 3) with request ``options``: both steps."""
    height, width = image_bgr.shape[:2]
    return plan_frame(frame_options(profile, options, detector.class_names), detector,
                      int(width), int(height))


def camera_regions(
    profile: CameraProfile, detector: DetectorLike, width: int, height: int
) -> I64:
    """(R, 4) int64 frame px: the regions ``guided`` runs at native resolution for a
    width x height frame of this camera (its band; cached per camera and size). The frame
    must fit the camera (`fit_geometry`)."""
    from app.pipeline.guided import MIN_OBJECT_HEIGHT_M, guided_regions, tallest_object_m

    settings = profile.detector
    min_height = (settings.min_object_height_m if settings else None) or MIN_OBJECT_HEIGHT_M
    return guided_regions(profile.geometry(), width, height, detector.info.input_size,
                          min_height, dynamic=detector.info.dynamic_hw,
                          max_height_m=tallest_object_m(profile))


def camera_zoom_regions(
    profile: CameraProfile, detector: DetectorLike, named: Sequence[str] | None,
    width: int, height: int, *, max_work_px: int | None = None,
) -> I64 | None:
    """(Z, 5) int64 frame px and zoom factor of the rows ``guided`` runs upscaled
    (`app.pipeline.guided.zoom_regions`): each row at the least zoom that brings the
    smallest ``named`` class (the request's classes, else the profile's) to the detector's
    reliable size, nearest rows first within ``ZOOM_BUDGET_PX`` and what ``max_work_px``
    (default MOHE_MAX_WORK_MPX) leaves beside the band and the whole-frame pass. None
    when no named class is smaller than the height the band is planned for (a camera of
    people and vehicles pays nothing extra) or the model has a fixed input size. The frame
    must fit the camera (`fit_geometry`)."""
    from app.core.config import get_settings
    from app.pipeline.guided import (
        MIN_OBJECT_HEIGHT_M,
        ZOOM_BUDGET_PX,
        typical_height_m,
        zoom_regions,
    )
    from app.pipeline.plausibility import rules_for

    if not named or not detector.info.dynamic_hw:
        return None
    rules = rules_for(profile, named)
    settings = profile.detector
    planned = (settings.min_object_height_m if settings else None) or MIN_OBJECT_HEIGHT_M
    typical = [typical_height_m(*bounds) for name in named
               if (bounds := rules.ranges_m.get(name)) is not None]
    small = [t for t in typical if t < planned]
    if not small:
        return None
    band = camera_regions(profile, detector, width, height)
    limit = get_settings().max_work_px if max_work_px is None else max_work_px
    budget = min(ZOOM_BUDGET_PX,
                 limit - detector.plan(width, height, "guided", band).pixels)
    rows = (int(band[:, 1].min()), int(band[:, 3].max())) if len(band) else None
    return zoom_regions(profile.geometry(), width, height, min(small),
                        model_px=detector.info.input_size, max_height_m=max(small),
                        budget_px=max(0, budget), band_rows=rows,
                        stride=detector.info.stride)

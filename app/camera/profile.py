"""Camera profiles: one JSON file per camera (``calibrations/<id>.json``).

A profile holds the intrinsics, lens distortion, the ground (exactly one of a homography,
ground markers, a mount or a plane), the ROI and the detection options of one camera.
`CameraProfile.geometry()` compiles it (app.camera.compile) to the numpy `CameraGeometry`
HE-Net runs on. This module is the schema and its validation only: files are read and
written by app.camera.store.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Annotated, Any, Literal, Self

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationInfo,
    field_validator,
    model_validator,
)

from app.camera.compile import compile_profile, ground_pose
from app.core.choices import InputMode
from app.core.types import F64
from app.geometry.calibrated import Coverage, FittedCalibration
from app.geometry.camera import CameraGeometry, DistortionModel, apply_homography, undistort_points
from app.geometry.fitting import check_marker_layout
from app.geometry.polygon import polygon_self_intersects

Finite = Annotated[float, Field(allow_inf_nan=False)]
Point = tuple[float, float]

_STRICT = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

#: Bounds on what one profile may hold, whichever way it arrives (PUT, a file, a reload):
#: the ROI's self-intersection check is quadratic in its vertices and a marker table is
#: fitted by RANSAC, so both are capped; text fields are capped so a profile stays small.
MAX_ROI_VERTICES = 256
MAX_MARKERS = 512
MAX_CLASSES = 80
MAX_NAME_CHARS = 64
MAX_DESCRIPTION_CHARS = 2000
MAX_MODEL_CHARS = 512
Name = Annotated[str, Field(max_length=MAX_NAME_CHARS)]
_COEFFICIENT_COUNT: dict[str, int] = {"none": 0, "plumb_bob": 5, "fisheye": 4}


#: The most entries each list of a profile is read with. A short numeric list (homography
#: rows, a position, a plane) gets 16; its own check then asks for the exact shape.
_LIST_CAPS = {"roi": MAX_ROI_VERTICES, "classes": MAX_CLASSES, "markers": MAX_MARKERS,
              "homography": 16, "camera_position": 16, "plane": 16}


def _count_first(value: Any, info: ValidationInfo) -> Any:
    """Refuse a list longer than its cap before its items are validated one by one, so a
    huge list costs a length check, not a parse of every item (which holds the interpreter
    and stalls every other request)."""
    limit = _LIST_CAPS[str(info.field_name)]
    if isinstance(value, (list, tuple)) and len(value) > limit:
        raise ValueError(f"List should have at most {limit} items, not {len(value)}")
    return value


def _matrix3(value: list[list[float]], name: str) -> list[list[float]]:
    if len(value) != 3 or any(len(row) != 3 for row in value):
        shape = [len(row) for row in value]
        raise ValueError(f"{name} must be 3x3, got rows of lengths {shape}")
    return value


class Intrinsics(BaseModel):
    """Either fx, fy, cx, cy (pixels) or a full 3x3 K (which may carry a skew K[0][1])."""

    model_config = _STRICT

    fx: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None
    fy: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None
    cx: Finite | None = None
    cy: Finite | None = None
    K: list[list[Finite]] | None = None

    @field_validator("K")
    @classmethod
    def _check_k(cls, value: list[list[float]] | None) -> list[list[float]] | None:
        if value is None:
            return None
        K = _matrix3(value, "K")
        if K[0][0] <= 0 or K[1][1] <= 0:
            raise ValueError(f"K focal lengths must be > 0, got fx={K[0][0]}, fy={K[1][1]}")
        if K[1][0] != 0 or K[2] != [0, 0, 1]:
            raise ValueError(
                f"K must have the form [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {value}"
            )
        return value

    @model_validator(mode="after")
    def _one_form(self) -> Self:
        parts = {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}
        given = [k for k, v in parts.items() if v is not None]
        if self.K is not None and given:
            raise ValueError(f"give either K or fx/fy/cx/cy, not both (also got {given})")
        if self.K is None and len(given) != 4:
            missing = [k for k in parts if k not in given]
            raise ValueError(f"intrinsics need fx, fy, cx and cy (or K); missing {missing}")
        return self

    def matrix(self) -> F64:
        """The 3x3 camera matrix K, pixels."""
        if self.K is not None:
            return np.array(self.K, dtype=np.float64)
        assert self.fx is not None and self.fy is not None
        assert self.cx is not None and self.cy is not None
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


class Distortion(BaseModel):
    """Lens model: none; plumb_bob (k1 k2 p1 p2 k3, OpenCV's 5 coefficients, as the paper);
    fisheye (OpenCV's k1 k2 k3 k4)."""

    model_config = _STRICT

    model: DistortionModel = "none"
    coefficients: list[Finite] = Field(default_factory=list)

    @model_validator(mode="after")
    def _count(self) -> Self:
        expected = _COEFFICIENT_COUNT[self.model]
        if len(self.coefficients) != expected:
            raise ValueError(
                f"coefficients: model {self.model!r} takes {expected} coefficients, "
                f"got {len(self.coefficients)}: {self.coefficients}"
            )
        return self


class Marker(BaseModel):
    """One ground marker: pixel (u, v) in the original image, ground (x right, z forward) m."""

    model_config = _STRICT

    u: Finite
    v: Finite
    x: Finite
    z: Finite


class Mount(BaseModel):
    """A camera ``height_m`` above flat ground, pitched down by ``pitch_deg`` and rolled by
    ``roll_deg`` (positive = image content turns clockwise); see GroundPose.from_mount."""

    model_config = _STRICT

    height_m: Annotated[float, Field(gt=0, allow_inf_nan=False)]
    pitch_deg: Annotated[float, Field(gt=-90, lt=90, allow_inf_nan=False)] = 0.0
    roll_deg: Annotated[float, Field(gt=-90, lt=90, allow_inf_nan=False)] = 0.0


class Ground(BaseModel):
    """Exactly one of:

    homography: 3x3 image -> ground (x, y_fwd) in metres, applied to undistorted pixels,
        with camera_position = the paper's A0 [x, y_fwd]: the depth of a foot is
        z = y_fwd / w + A0[1] (default [0, 0]);
    markers: ground markers, fitted at load both as a free homography (RANSAC threshold
        ransac_threshold_m on the ground) and as a rigid pose (PnP, threshold pnp_threshold_px);
        camera_position then defaults to minus the fitted camera position in their frame;
    mount: height, pitch and roll over flat ground;
    plane: [a, b, c, d] with a·x + b·y + c·z + d = 0 in camera coordinates (y down).
    """

    model_config = _STRICT

    homography: list[list[Finite]] | None = None
    camera_position: list[Finite] | None = None
    markers: Annotated[list[Marker], Field(max_length=MAX_MARKERS)] | None = None
    ransac_threshold_m: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None
    pnp_threshold_px: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None
    mount: Mount | None = None
    plane: list[Finite] | None = None

    _count_first = field_validator(
        "homography", "camera_position", "plane", "markers", mode="before")(_count_first)

    @field_validator("homography")
    @classmethod
    def _check_homography(cls, value: list[list[float]] | None) -> list[list[float]] | None:
        if value is None:
            return None
        H = np.array(_matrix3(value, "homography"), dtype=np.float64)
        sv = np.linalg.svd(H, compute_uv=False)
        if sv[0] == 0 or sv[2] / sv[0] < 1e-12:
            raise ValueError(f"homography must be invertible, got {value}")
        return value

    @field_validator("camera_position")
    @classmethod
    def _check_position(cls, value: list[float] | None) -> list[float] | None:
        if value is not None and len(value) != 2:
            raise ValueError(f"camera_position must be [x, y_fwd] in metres, got {value}")
        return value

    @field_validator("markers")
    @classmethod
    def _check_markers(cls, value: list[Marker] | None) -> list[Marker] | None:
        if value is not None:
            check_marker_layout(np.array([[m.u, m.v] for m in value]).reshape(-1, 2), "(u, v)")
            check_marker_layout(np.array([[m.x, m.z] for m in value]).reshape(-1, 2), "(x, z)")
        return value

    @field_validator("plane")
    @classmethod
    def _check_plane(cls, value: list[float] | None) -> list[float] | None:
        if value is None:
            return None
        if len(value) != 4:
            raise ValueError(f"plane must be [a, b, c, d], got {value}")
        if math.hypot(*value[:3]) == 0:
            raise ValueError(f"plane normal (a, b, c) must be non-zero, got {value}")
        if value[3] == 0:
            raise ValueError(f"plane passes through the camera (d = 0), got {value}")
        return value

    @model_validator(mode="after")
    def _exactly_one(self) -> Self:
        kinds = {
            "homography": self.homography, "markers": self.markers,
            "mount": self.mount, "plane": self.plane,
        }
        given = [k for k, v in kinds.items() if v is not None]
        if len(given) != 1:
            raise ValueError(
                f"ground needs exactly one of homography, markers, mount, plane; got {given}"
            )
        if self.camera_position is not None and given[0] not in ("homography", "markers"):
            raise ValueError(f"camera_position applies to homography or markers, not {given[0]}")
        thresholds = [self.ransac_threshold_m, self.pnp_threshold_px]
        if given[0] != "markers" and any(t is not None for t in thresholds):
            raise ValueError("ransac_threshold_m / pnp_threshold_px apply to markers only")
        return self

    @property
    def kind(self) -> Literal["homography", "markers", "mount", "plane"]:
        """Which of the four ground forms this is."""
        if self.homography is not None:
            return "homography"
        if self.markers is not None:
            return "markers"
        return "mount" if self.mount is not None else "plane"


class DetectorOptions(BaseModel):
    """Per-camera detector settings; None means the service's default."""

    model_config = _STRICT

    model: Annotated[str, Field(min_length=1, max_length=MAX_MODEL_CHARS)] | None = None
    input_mode: InputMode | None = None
    input_size: Annotated[int, Field(gt=0)] | None = None
    #: ``guided`` mode: the smallest object of interest, metres (default 1.0).
    min_object_height_m: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None


class Plausibility(BaseModel):
    """Per-camera plausibility (app.pipeline.plausibility): height ranges in metres by class
    name over the defaults (null: never plausible), the least box height in pixels
    (None: the default), and ground_sigma_m, the σ in metres of the ground's height off the
    camera's plane 10 m ahead (None: 0, the ground is the plane)."""

    model_config = _STRICT

    heights_m: Annotated[dict[Name, tuple[Finite, Finite] | None],
                         Field(max_length=MAX_CLASSES)] = Field(default_factory=dict)
    min_box_height_px: Annotated[float, Field(ge=0, allow_inf_nan=False)] | None = None
    ground_sigma_m: Annotated[float, Field(ge=0, le=10, allow_inf_nan=False)] | None = None

    @field_validator("heights_m")
    @classmethod
    def _check_ranges(
        cls, value: dict[str, tuple[float, float] | None]
    ) -> dict[str, tuple[float, float] | None]:
        for name, bounds in value.items():
            if bounds is not None and not 0.0 <= bounds[0] < bounds[1]:
                raise ValueError(
                    f"heights_m[{name!r}] must be [low, high] metres with 0 <= low < high, "
                    f"got {list(bounds)}"
                )
        return value


class Calibration(BaseModel):
    """How a fitted ground (and focal length) was obtained and how well it is known.

    method: ``walk`` / ``auto`` (people walking) or ``markers``. parameters: the fitted
    parameters in the order of ``covariance``: height_m, pitch_deg, roll_deg and, when they
    were fitted too, focal_px and k1 (the plumb_bob lens's first coefficient).
    covariance: (P, P) in m, degrees, px and k1's unit, jointly.
    rms_px: RMS residual of the fit; observations / inliers: rows given and kept.
    posture_sigma_m: the walkers' fitted height scatter; model_sigma_rel: the model-error
    floor (a share of a height) two halves of the walk showed; coverage: the feet's image
    box (foot_u_px, foot_v_px, undistorted) and depth_m range the calibration covered.
    HE-Net adds the height uncertainty this covariance implies to ``height_sigma_m``.
    """

    model_config = _STRICT

    method: Literal["walk", "auto", "markers"]
    parameters: list[str]
    covariance: list[list[Finite]]
    rms_px: Annotated[float, Field(ge=0, allow_inf_nan=False)] | None = None
    observations: Annotated[int, Field(ge=0)] | None = None
    inliers: Annotated[int, Field(ge=0)] | None = None
    posture_sigma_m: Annotated[float, Field(ge=0, allow_inf_nan=False)] | None = None
    model_sigma_rel: Annotated[float, Field(ge=0, allow_inf_nan=False)] | None = None
    coverage: dict[Literal["foot_u_px", "foot_v_px", "depth_m"],
                   Annotated[list[Finite], Field(min_length=2, max_length=2)]] | None = None

    @model_validator(mode="after")
    def _check(self) -> Self:
        mount = ["height_m", "pitch_deg", "roll_deg"]
        allowed = [mount, [*mount, "focal_px"], [*mount, "k1"], [*mount, "focal_px", "k1"]]
        if self.parameters not in allowed:
            raise ValueError(
                f"parameters must be one of {allowed}, got {self.parameters}")
        p = len(self.parameters)
        C = np.array(self.covariance, dtype=np.float64)
        if C.shape != (p, p):
            raise ValueError(f"covariance must be {p}x{p} for {p} parameters, got "
                             f"{[len(r) for r in self.covariance]}")
        if not np.allclose(C, C.T, rtol=1e-6, atol=1e-12):
            raise ValueError(f"covariance must be symmetric, got {self.covariance}")
        if np.linalg.eigvalsh(C).min() < -1e-9 * max(float(np.abs(C).max()), 1e-300):
            raise ValueError(f"covariance must be positive semi-definite, got {self.covariance}")
        return self

    def matrix(self) -> F64:
        """(P, P) covariance."""
        return np.array(self.covariance, dtype=np.float64)

    def fitted(self) -> FittedCalibration:
        """The calibration as HE-Net's uncertainty takes it (app.geometry.calibrated)."""
        c = self.coverage
        coverage = None if c is None or len(c) < 3 else Coverage(
            (c["foot_u_px"][0], c["foot_u_px"][1]), (c["foot_v_px"][0], c["foot_v_px"][1]),
            (c["depth_m"][0], c["depth_m"][1]))
        return FittedCalibration(tuple(self.parameters), self.matrix(),
                                 self.model_sigma_rel or 0.0, coverage)


class SourceOptions(BaseModel):
    """A camera the service pulls frames from (see app.sources).

    url: rtsp://, http(s):// (MJPEG or a video) or a video file path; fps: the most frames
    per second measured (None: as fast as the pipeline measures); loop: replay a file.
    """

    model_config = _STRICT

    url: Annotated[str, Field(min_length=1, max_length=2048)]
    fps: Annotated[float, Field(gt=0, le=120, allow_inf_nan=False)] | None = None
    loop: bool = False

    @field_validator("url")
    @classmethod
    def _check_url(cls, value: str) -> str:
        from app.core.urls import source_kind

        source_kind(value)  # names an unsupported scheme
        return value


class CameraProfile(BaseModel):
    """One camera: see the module docstring for the file form and Ground for the ground.

    image_size: [width, height] px. roi: polygon in undistorted pixels (3 to 256 vertices,
    not self-intersecting), None = the whole frame. classes: COCO names to measure, None = all.
    confidence: the detector threshold c0. sigma_px: image noise for height_sigma_m.
    plausibility: per-class height ranges and the least box height, over the defaults.
    source: a camera the service pulls frames from, None for push-only cameras.
    """

    model_config = _STRICT

    id: Annotated[str, Field(max_length=MAX_NAME_CHARS)] = ""
    description: Annotated[str, Field(max_length=MAX_DESCRIPTION_CHARS)] | None = None
    image_size: tuple[Annotated[int, Field(gt=0)], Annotated[int, Field(gt=0)]]
    intrinsics: Intrinsics
    distortion: Distortion = Field(default_factory=Distortion)
    ground: Ground
    roi: Annotated[list[tuple[Finite, Finite]], Field(max_length=MAX_ROI_VERTICES)] | None = None
    classes: Annotated[list[Name], Field(max_length=MAX_CLASSES)] | None = None
    confidence: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)] = 0.25
    detector: DetectorOptions | None = None
    plausibility: Plausibility | None = None
    sigma_px: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 1.0
    calibration: Calibration | None = None
    source: SourceOptions | None = None

    _geometry: CameraGeometry | None = PrivateAttr(default=None)

    _count_first = field_validator("roi", "classes", mode="before")(_count_first)

    @field_validator("roi")
    @classmethod
    def _check_roi(cls, value: list[Point] | None) -> list[Point] | None:
        if value is None:
            return None
        if len(value) < 3:
            raise ValueError(f"roi needs at least 3 vertices, got {len(value)}: {value}")
        if polygon_self_intersects(np.array(value, dtype=np.float64)):
            raise ValueError(f"roi polygon intersects itself: {value}")
        return value

    @field_validator("classes")
    @classmethod
    def _check_classes(cls, value: list[str] | None) -> list[str] | None:
        if value is not None and (not value or any(not c.strip() for c in value)):
            raise ValueError(f"classes must be non-empty names (or null for all), got {value}")
        return value

    @model_validator(mode="after")
    def _intrinsics_fit_the_image(self) -> Self:
        # A principal point more than an image away from the image, or a focal length off
        # by orders of magnitude, is no camera: refused here, before anything solves with K.
        K = self.intrinsics.matrix()
        w, h = self.image_size
        side = float(max(w, h))
        cx, cy = float(K[0, 2]), float(K[1, 2])
        if not (-w <= cx <= 2 * w and -h <= cy <= 2 * h):
            raise ValueError(
                f"intrinsics: the principal point ({cx:.6g}, {cy:.6g}) px lies more than an "
                f"image away from the {w}x{h} image_size")
        for name, f in (("fx", float(K[0, 0])), ("fy", float(K[1, 1]))):
            if not 0.01 * side <= f <= 1000 * side:
                raise ValueError(
                    f"intrinsics: {name} = {f:.6g} px is not a focal length of a {w}x{h} "
                    f"image_size camera (between {0.01 * side:g} and {1000 * side:g} px)")
        if abs(float(K[0, 1])) > 10 * float(K[0, 0]):
            raise ValueError(f"intrinsics: skew {float(K[0, 1]):.6g} is not a camera's")
        return self

    @model_validator(mode="after")
    def _calibration_applies(self) -> Self:
        c = self.calibration
        if c is None:
            return self
        if self.ground.kind not in ("mount", "markers"):
            raise ValueError(
                f"calibration: a fitted covariance applies to a mount or markers ground, "
                f"not {self.ground.kind}")
        K = self.intrinsics.matrix()
        if "focal_px" in c.parameters and (K[0, 1] != 0 or K[0, 0] != K[1, 1]):
            raise ValueError("calibration: focal_px is fitted for square pixels (fx = fy, "
                             f"no skew), got K {K.tolist()}")
        if "k1" in c.parameters and self.distortion.model != "plumb_bob":
            raise ValueError("calibration: a fitted k1 is the plumb_bob lens's first "
                             f"coefficient, got distortion model {self.distortion.model!r}")
        return self

    def _camera_summary(self) -> str:
        """The other fields a ground check depends on, for its error message."""
        return (
            f"image_size {list(self.image_size)}, intrinsics K {self.intrinsics.matrix().tolist()}"
            f" and distortion {self.distortion.model} {list(self.distortion.coefficients)}"
        )

    @model_validator(mode="after")
    def _ground_ahead(self) -> Self:
        # The bottom centre of the frame must see the ground in front of the camera;
        # otherwise the ground (or its sign convention) is wrong for this camera.
        K = self.intrinsics.matrix()
        w, h = self.image_size
        bottom = undistort_points(
            np.array([[0.5 * (w - 1), h - 1.0]]), K, self.distortion.model,
            np.array(self.distortion.coefficients, dtype=np.float64),
        )
        g = self.ground
        if g.homography is not None:
            mapped = apply_homography(np.array(g.homography), bottom)[0]
            a0 = g.camera_position or [0.0, 0.0]
            z = mapped[1] / mapped[2] + a0[1] if mapped[2] != 0 else -math.inf
            if not z > 0:
                raise ValueError(
                    f"ground.homography: the image bottom centre maps to y_fwd/w + A0[1] = "
                    f"{z:.4g} m, not in front of the camera; got {g.homography} "
                    f"with {self._camera_summary()}"
                )
        elif g.mount is not None or g.plane is not None:
            pose = ground_pose(g)
            assert pose is not None
            ray = np.linalg.solve(K, np.array([bottom[0, 0], bottom[0, 1], 1.0]))
            if not ray @ pose.up < 0:
                field, value = ("mount", g.mount) if g.mount is not None else ("plane", g.plane)
                raise ValueError(
                    f"ground.{field}: the image bottom centre does not see the ground "
                    f"ahead of the camera; got {value} with {self._camera_summary()}"
                )
        else:
            # Fitting is the only full check of a marker table: its result is kept, so a
            # profile's markers are fitted once per load.
            try:
                self._geometry = compile_profile(self)
            except ValueError as exc:
                raise ValueError(f"ground.markers: {exc}") from exc
        return self

    def __eq__(self, other: object) -> bool:
        """Profiles are equal when they declare the same camera: the fields as given; the
        compiled geometry (built on first use) is not part of a profile's identity."""
        if not isinstance(other, CameraProfile):
            return NotImplemented
        return type(self) is type(other) and self.__dict__ == other.__dict__

    __hash__ = None  # type: ignore[assignment]  # profiles hold lists: never hashable

    def geometry(self) -> CameraGeometry:
        """The compiled numpy form, built once per profile (a marker table is fitted once,
        by validation, and kept)."""
        if self._geometry is None:
            self._geometry = compile_profile(self)
        return self._geometry

    def model_copy(self, *, update: Mapping[str, Any] | None = None, deep: bool = False) -> Self:
        """A validated copy with ``update`` applied (the compiled geometry is rebuilt)."""
        data = self.model_dump()
        data.update(update or {})
        return type(self).model_validate(data)

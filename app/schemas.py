"""The wire format: what each endpoint returns (the OpenAPI document's models), shared by
the server and app.client."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from app.core.choices import MeasuredFrom, MethodChoice


class FrameSize(BaseModel):
    width: int = Field(description="frame width in pixels")
    height: int = Field(description="frame height in pixels")


# The measurement's fields, alike in an /estimate object and a POST /measure object.
FootPx = Annotated[list[float | None], Field(
    description="undistorted foot point (bottom middle) [u, v], px")]
HeadPx = Annotated[list[float | None], Field(
    description="undistorted head point (top middle) [u, v], px")]
InRoi = Annotated[bool, Field(description="whether the foot lies inside the camera's ROI")]
DistanceM = Annotated[float | None, Field(
    description="depth of the foot along the optical axis, m")]
GroundXzM = Annotated[list[float] | None, Field(
    description="foot on the ground [x right, z fwd], m")]
HeightM = Annotated[float | None, Field(
    description="object height, m; null when not measurable")]
HeightSigmaM = Annotated[float | None, Field(
    description="1-σ height uncertainty, m: pixel noise and calibration added in squares")]
HeightSigmaPixelM = Annotated[float | None, Field(
    description="the part of height_sigma_m from sigma_px of image noise, m")]
HeightSigmaCalibrationM = Annotated[float | None, Field(
    description="the part from the camera's fitted calibration covariance, m "
    "(0 for a profile without one)")]
Reason = Annotated[str | None, Field(
    description="why height_m is null (outside_roi, implausible_height, box_too_small, …)")]


class MeasuredObject(BaseModel):
    label: str = Field(description="class name, e.g. 'person': the class the box's size and "
                       "the detector's scores agree on")
    class_id: int
    confidence: float = Field(ge=0, le=1, description="the detector's score for the box")
    detector_label: str | None = Field(
        None, description="the detector's own class, sent only where it differs from label "
        "(a 0.21 m 'person' whose runner-up class was 'bottle' is a bottle)")
    label_confidence: float | None = Field(
        None, ge=0, le=1, description="posterior probability of label among the detector's "
        "top classes for the box, weighed by how likely each class is at the measured height")
    box: list[float] = Field(description="[x1, y1, x2, y2] in pixels of the frame sent")
    foot_px: FootPx
    head_px: HeadPx
    in_roi: InRoi
    distance_m: DistanceM
    ground_xz_m: GroundXzM
    height_m: HeightM
    height_raw_m: float | None = Field(
        None, description="the geometry's height before the plausibility check, m (kept for "
        "objects with reason implausible_height or box_too_small)"
    )
    height_sigma_m: HeightSigmaM
    height_sigma_pixel_m: HeightSigmaPixelM = None
    height_sigma_calibration_m: HeightSigmaCalibrationM = None
    reason: Reason
    track_id: int | None = Field(None, description="stable track id (streams only)")
    track_height_m: float | None = Field(None, description="robust height over the track, m")
    measured_from: MeasuredFrom = Field(
        "box", description="where foot_px and head_px come from: the box edges, or MoveNet's "
        "ankles and face (people=keypoints, for people whose ankle and face were confident); "
        "sent only with people=keypoints (absent: box)"
    )


class Timings(BaseModel):
    decode: float = 0.0
    preprocess: float = 0.0
    inference: float = Field(0.0, description="ONNX session run alone, ms")
    postprocess: float = 0.0
    geometry: float = 0.0
    pose: float = Field(0.0, description="MoveNet on the plausible person boxes, ms; sent only "
                        "with people=keypoints")
    total: float = 0.0


class EstimateResponse(BaseModel):
    camera: str
    frame: FrameSize
    objects: list[MeasuredObject]
    counts: dict[str, int] = Field(
        default_factory=dict,
        description="objects with a (plausible) height by class name; implausible ones and "
        "ones without a height are not counted",
    )
    timings_ms: Timings
    model: str
    method: Literal["mohe", "vertical"]


class ErrorResponse(BaseModel):
    error: str = Field(description="stable machine-readable code")
    detail: str = Field(description="what was wrong and what is allowed")


class SourceStatus(BaseModel):
    """A pulled source's state (app.sources.worker); the URL's password is masked."""

    url: str
    state: Literal["connecting", "live", "behind", "reconnecting", "stopped", "error"]
    reason: str | None = None
    fps_target: float | None = None
    frames_read: int = 0
    frames_measured: int = 0
    frames_skipped: int = 0
    last_frame_time: float | None = Field(None, description="epoch seconds")
    reconnects: int = 0
    retry_in_s: float | None = Field(None, description="the backoff before the next attempt")
    retry_at: float | None = Field(None, description="epoch seconds of the next attempt")
    next_retry_in_s: float | None = Field(None, description="seconds left to the next attempt")
    fps_achieved: float | None = Field(None, description="frames measured per second, last 10 s")
    frames_refused: int = Field(0, description="frames refused by a limit (source stopped)")


class CameraSummary(BaseModel):
    id: str
    status: Literal["ready", "error"]
    error: str | None = None
    image_size: list[int] | None = None
    ground: str | None = Field(None, description="homography | markers | mount | plane")
    default_method: str | None = None
    classes: list[str] | None = None
    confidence: float | None = None
    model: str | None = None
    input_mode: str | None = None
    frames_processed: int = 0
    frames_dropped: int = 0
    fps_recent: float = Field(0.0, description="frames per second over the last 10 s")
    source: SourceStatus | None = Field(None, description="the pulled source, if any")
    owner: str | None = Field(None, description="fleet mode: the replica pulling the camera's "
                              "source (null: none, or a single process)")


class CameraList(BaseModel):
    default_camera: str | None
    cameras: list[CameraSummary]


class Health(BaseModel):
    status: Literal["ok"]


class Readiness(BaseModel):
    ready: bool
    cameras_ready: int
    cameras_error: int
    models: list[str]
    detail: str | None = None


class StreamResult(BaseModel):
    """One /stream message as the client reads it: the frame's ``seq``, the frames dropped
    so far, and either the measured frame or the error that frame got."""

    seq: int = Field(description="the client's frame number (sent or counted from 1)")
    dropped: int = Field(description="frames replaced by newer ones so far (latest frame wins)")
    frame: EstimateResponse | None = None
    error: ErrorResponse | None = None


# POST /measure: heights of given head/foot point pairs (no image).
# Pixels far outside any frame are typing errors (and overflow the maths): refused.
Pixel = Annotated[float, Field(allow_inf_nan=False, ge=-1e6, le=1e6)]
MAX_POINTS = 10_000


class PointPair(BaseModel):
    """One object: its head (top middle) and foot (bottom middle), raw pixels (u, v)."""

    model_config = ConfigDict(extra="forbid")

    head_px: tuple[Pixel, Pixel]
    foot_px: tuple[Pixel, Pixel]


class PointsFrame(BaseModel):
    """The size of the frame the points were clicked on, if not the profile's."""

    model_config = ConfigDict(extra="forbid")

    width: Annotated[int, Field(gt=0)]
    height: Annotated[int, Field(gt=0)]


class MeasureRequest(BaseModel):
    """Point pairs to measure with a camera's profile."""

    model_config = ConfigDict(extra="forbid")

    points: Annotated[list[PointPair], Field(min_length=1, max_length=MAX_POINTS)]
    method: MethodChoice = "auto"
    sigma_px: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None
    frame: PointsFrame | None = None


class MeasuredPoint(BaseModel):
    """One pair measured: the measurement fields of an /estimate object."""

    foot_px: FootPx
    head_px: HeadPx
    in_roi: InRoi
    distance_m: DistanceM
    ground_xz_m: GroundXzM
    height_m: HeightM
    height_sigma_m: HeightSigmaM
    height_sigma_pixel_m: HeightSigmaPixelM
    height_sigma_calibration_m: HeightSigmaCalibrationM
    reason: Reason


class MeasureResponse(BaseModel):
    """POST /measure: the camera, the method used and one result per pair, in order."""

    camera: str = Field(description="the camera whose profile measured the pairs")
    method: Literal["mohe", "vertical"] = Field(
        description="the height method used: the request's, or the camera's with auto")
    objects: list[MeasuredPoint] = Field(description="one result per pair, in order")

"""POST /measure: heights of given head/foot point pairs, no image, no detector."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query
from pydantic import BaseModel, ConfigDict, Field

from app.api.deps import Authorized, Service
from app.api.schemas import ErrorResponse
from app.core.names import MethodChoice
from app.pipeline.points import measure_points

router = APIRouter(dependencies=[Authorized])
Finite = Annotated[float, Field(allow_inf_nan=False)]
MAX_POINTS = 10_000


class PointPair(BaseModel):
    """One object: its head (top middle) and foot (bottom middle), raw pixels (u, v)."""

    model_config = ConfigDict(extra="forbid")

    head_px: tuple[Finite, Finite]
    foot_px: tuple[Finite, Finite]


class FrameSize(BaseModel):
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
    frame: FrameSize | None = None


class MeasuredPoint(BaseModel):
    """One pair measured: as an /estimate object's measurement fields."""

    foot_px: list[float | None]
    head_px: list[float | None]
    in_roi: bool
    distance_m: float | None
    ground_xz_m: list[float] | None
    height_m: float | None
    height_sigma_m: float | None
    height_sigma_pixel_m: float | None
    height_sigma_calibration_m: float | None
    reason: str | None


class MeasureResponse(BaseModel):
    camera: str
    method: str
    objects: list[MeasuredPoint]


@router.post(
    "/measure",
    response_model=MeasureResponse,
    responses={
        code: {"model": ErrorResponse, "description": text}
        for code, text in {
            401: "missing or wrong API key (only when MOHE_API_KEY is set)",
            404: "unknown camera",
            422: "bad points or option, or a method the camera's ground does not allow",
            503: "not ready or camera in error",
        }.items()
    },
    summary="Measure the heights of given head/foot pixel pairs (no image)",
)
async def measure(
    service: Service,
    body: MeasureRequest,
    camera: Annotated[
        str | None, Query(max_length=128, description="camera id; default MOHE_DEFAULT_CAMERA")
    ] = None,
) -> dict[str, Any]:
    entry = service.camera(camera)
    assert entry.profile is not None
    size = (body.frame.width, body.frame.height) if body.frame is not None else None
    method, objects = measure_points(
        entry.profile, [p.head_px for p in body.points], [p.foot_px for p in body.points],
        method=body.method, sigma_px=body.sigma_px, frame_size=size,
    )
    return {"camera": entry.id, "method": method, "objects": objects}

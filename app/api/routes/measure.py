"""POST /measure: heights of given head/foot point pairs, no image, no detector."""

from __future__ import annotations

from typing import Annotated

import orjson
from fastapi import APIRouter, Query, Response

from app.api.deps import Authorized, Service, error_docs
from app.pipeline.points import measure_points
from app.pipeline.result_json import points_to_dict
from app.schemas import MeasureRequest, MeasureResponse

router = APIRouter(dependencies=[Authorized])


@router.post(
    "/measure",
    response_model=MeasureResponse,
    responses=error_docs({
        401: "missing or wrong API key (only when MOHE_API_KEY is set)",
        404: "unknown camera",
        422: "bad points or option, or a method the camera's ground does not allow",
        503: "not ready or camera in error",
    }),
    summary="Measure the heights of given head/foot pixel pairs (no image)",
)
async def measure(
    service: Service,
    body: MeasureRequest,
    camera: Annotated[
        str | None, Query(max_length=128, description="camera id; default MOHE_DEFAULT_CAMERA")
    ] = None,
) -> Response:
    entry = service.camera(camera)
    assert entry.profile is not None
    size = (body.frame.width, body.frame.height) if body.frame is not None else None
    heights = measure_points(
        entry.profile, [p.head_px for p in body.points], [p.foot_px for p in body.points],
        method=body.method, sigma_px=body.sigma_px, frame_size=size,
    )
    return Response(orjson.dumps(points_to_dict(entry.id, heights)),
                    media_type="application/json")

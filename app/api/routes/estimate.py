"""POST /estimate: one image in, heights out (JSON, or an annotated JPEG)."""

from __future__ import annotations

from typing import Annotated, Any

import orjson
from fastapi import APIRouter, Query, Request
from fastapi.responses import Response

from app.api.deps import Authorized, Service, error_docs
from app.api.uploads import image_bytes
from app.pipeline.admit import result_header
from app.pipeline.options import EstimateQuery
from app.schemas import EstimateResponse

router = APIRouter(dependencies=[Authorized])

ERRORS = error_docs({
    400: "not an image, corrupt, truncated, bad multipart/JSON/base64",
    401: "missing or wrong API key (only when MOHE_API_KEY is set)",
    404: "unknown camera",
    413: "upload over MOHE_MAX_UPLOAD_MB, or image over MOHE_MAX_PIXELS",
    415: "unsupported content type",
    422: "bad option, or an option this camera cannot serve",
    503: "not ready, camera in error, or the detector failed on this frame",
})

_BODY_DOC: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "description": "The image: raw bytes, a multipart field 'file', or JSON base64.",
        "content": {
            **{
                t: {"schema": {"type": "string", "format": "binary"}}
                for t in ("image/jpeg", "image/png", "image/webp", "image/bmp")
            },
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "properties": {"file": {"type": "string", "format": "binary"}},
                    "required": ["file"],
                }
            },
            "application/json": {
                "schema": {
                    "type": "object",
                    "properties": {"image": {"type": "string", "format": "byte"}},
                    "required": ["image"],
                }
            },
        },
    }
}


@router.post(
    "/estimate",
    response_model=EstimateResponse,
    responses={
        **ERRORS,
        200: {
            "description": "Heights as JSON; with annotate=1 or Accept: image/jpeg, the annotated "
            "frame as JPEG and the same JSON in the X-Mohe-Result header.",
            "content": {"image/jpeg": {"schema": {"type": "string", "format": "binary"}}},
        },
    },
    openapi_extra=_BODY_DOC,
    summary="Measure the heights of the objects in one image",
)
async def estimate(
    request: Request, service: Service, query: Annotated[EstimateQuery, Query()]
) -> Response:
    entry = service.camera(query.camera)
    # Options this camera cannot serve are refused before the body is read.
    options = service.check(entry, query.options())
    data = await image_bytes(request, service.settings.max_upload_bytes)
    wants_jpeg = bool(query.annotate) or "image/jpeg" in request.headers.get("accept", "")
    measured = await service.run_async(
        data, entry, options, annotate=wants_jpeg, tiles=query.annotate == "tiles"
    )
    if measured.jpeg is not None:
        limit = int(service.settings.max_result_header_kb * 1024)
        header, omitted = result_header(measured.body, limit)
        if omitted:
            service.metrics.limit_refusals.labels("result_header").inc()
        return Response(measured.jpeg, media_type="image/jpeg", headers={"X-Mohe-Result": header})
    return Response(orjson.dumps(measured.body), media_type="application/json")

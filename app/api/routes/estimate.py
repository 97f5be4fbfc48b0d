"""POST /estimate: one image in, heights out (JSON, or an annotated JPEG)."""

from __future__ import annotations

import asyncio
import functools
from typing import Annotated, Any, Literal

import orjson
from fastapi import APIRouter, Query, Request
from fastapi.responses import Response

from app.api.body import image_bytes
from app.api.deps import Authorized, State
from app.api.schemas import ErrorResponse, EstimateResponse
from app.api.state import CameraEntry, ServiceState, TrackerLike
from app.core.errors import InferenceFailed
from app.pipeline.annotate import draw_result, encode_jpeg
from app.pipeline.decode import decode_timed
from app.pipeline.estimate import EstimateOptions, FrameResult, estimate_frame, resolve_classes
from app.pipeline.report import result_to_dict

router = APIRouter(dependencies=[Authorized])

_ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorResponse, "description": text}
    for code, text in {
        400: "not an image, corrupt, truncated, bad multipart/JSON/base64",
        401: "missing or wrong API key (only when MOHE_API_KEY is set)",
        404: "unknown camera",
        413: "upload over MOHE_MAX_UPLOAD_MB, or image over MOHE_MAX_PIXELS",
        415: "unsupported content type",
        422: "bad option",
        503: "not ready, camera in error, or the detector failed on this frame",
    }.items()
}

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


def split_classes(classes: list[str] | None) -> tuple[str, ...] | None:
    """``?classes=person,car`` or repeated ``?classes=`` to a tuple of names."""
    if not classes:
        return None
    names = tuple(n.strip() for item in classes for n in item.split(",") if n.strip())
    return names or None


async def run_frame(
    state: ServiceState,
    entry: CameraEntry,
    data: bytes,
    options: EstimateOptions,
    *,
    annotate: bool,
    tracker: TrackerLike | None = None,
) -> tuple[dict[str, Any], bytes | None]:
    """Decode, detect and measure off the event loop; count it; the JSON body (+ JPEG).

    Decoding and drawing run on the shared thread pool and the detector on the inference
    executor, so one frame's decode overlaps another frame's session run; ``state.admission``
    bounds how many frames are decoded at once.
    """
    assert entry.profile is not None
    profile = entry.profile
    detector = state.detector_for(entry)
    async with state.admission:
        frame, decode_ms = await asyncio.to_thread(
            decode_timed, data, max_pixels=state.settings.max_pixels
        )
        loop = asyncio.get_running_loop()
        try:
            result = await loop.run_in_executor(
                state.executor,
                functools.partial(
                    estimate_frame, frame.bgr, profile, detector, options, decode_ms=decode_ms
                ),
            )
        except InferenceFailed:
            state.metrics.failures.labels(entry.id).inc()
            raise

        def finish(result: FrameResult) -> tuple[dict[str, Any], bytes | None, FrameResult]:
            if tracker is not None:
                result = tracker.update(result)
            body = result_to_dict(result, model=entry.model_name or "")
            jpeg = None
            if annotate:
                jpeg = encode_jpeg(draw_result(frame.bgr, result, profile.geometry().roi))
            return body, jpeg, result

        body, jpeg, result = await asyncio.to_thread(finish, result)
    state.count_result(entry, result, body)
    return body, jpeg


@router.post(
    "/estimate",
    response_model=EstimateResponse,
    responses={
        **_ERRORS,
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
    request: Request,
    state: State,
    camera: Annotated[
        str | None, Query(max_length=128, description="camera id; default MOHE_DEFAULT_CAMERA")
    ] = None,
    conf: Annotated[float | None, Query(ge=0, le=1, description="confidence c0")] = None,
    classes: Annotated[
        list[str] | None, Query(description="COCO class names, comma-separated or repeated")
    ] = None,
    method: Annotated[
        Literal["auto", "mohe", "vertical"], Query(description="height method")
    ] = "auto",
    input_mode: Annotated[
        Literal["fixed", "native", "tiles"] | None, Query(description="detector input mode")
    ] = None,
    annotate: Annotated[bool, Query(description="return the annotated JPEG")] = False,
) -> Response:
    entry = state.camera(camera)
    options = EstimateOptions(
        conf=conf, classes=split_classes(classes), method=method, input_mode=input_mode
    )
    # An unknown class is refused before the body is read or the detector runs.
    resolve_classes(options.classes, state.detector_for(entry).class_names)
    data = await image_bytes(request, state.settings.max_upload_bytes)
    wants_jpeg = annotate or "image/jpeg" in request.headers.get("accept", "")
    body, jpeg = await run_frame(state, entry, data, options, annotate=wants_jpeg)
    if jpeg is not None:
        return Response(
            jpeg, media_type="image/jpeg", headers={"X-Mohe-Result": orjson.dumps(body).decode()}
        )
    return Response(orjson.dumps(body), media_type="application/json")

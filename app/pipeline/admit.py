"""Admission: what a frame will cost, refused from its header before any pixel is decoded.

Every check here reads only the encoded header (format, stored size, EXIF orientation) and
the frame's plan (`app.pipeline.plan`), so it costs microseconds whatever the frame claims.
Order: smallest side, decoded pixels, orientation, aspect ratio, detector work.

Orientation: a camera profile describes the sensor's pixel grid (K, distortion, ground and
ROI are in stored pixels). A frame whose EXIF tag asks a viewer to turn it is refused (422
``exif_orientation``) by default, or, with ``MOHE_EXIF_ORIENTATION=sensor``, measured as
stored. It is never turned: turning the pixels without turning the profile is what made the
paper's walker 1.37 m instead of 1.84 m.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import orjson

from app.core.errors import ImageError, PayloadTooLarge
from app.pipeline.decode import ORIENTATIONS, ImageHeader, check_frame_size
from app.pipeline.plan import DetectorLike, FrameOptions, FramePlan, plan_frame


@dataclass(frozen=True)
class FrameLimits:
    """What one frame may cost: decoded pixels, detector input pixels, the EXIF policy."""

    max_pixels: int
    max_work_px: int
    exif_orientation: Literal["refuse", "sensor"] = "refuse"


def admit(
    header: ImageHeader,
    options: FrameOptions,
    detector: DetectorLike,
    limits: FrameLimits,
    *,
    reducible: bool = False,
) -> FramePlan:
    """The frame's plan (`plan_frame`), or the error that refuses it.

    Raises ImageError 400 (zero size), 422 (image_too_small, exif_orientation),
    PayloadTooLarge 413 (too_many_pixels, over_work_budget), InvalidOption 422 (aspect
    ratio not the camera's, an input mode this model cannot run).
    """
    check_frame_size(header, limits.max_pixels)
    fmt, width, height = header.format, header.width, header.height
    if header.orientation not in (None, 1) and limits.exif_orientation == "refuse":
        turn = ORIENTATIONS.get(header.orientation, "unknown")
        raise ImageError(
            f"the {fmt} carries EXIF orientation {header.orientation} ({turn}); camera "
            f"profiles describe the sensor's pixel grid, so frames are measured as stored and "
            "never turned: send the stored pixels without the tag (or with orientation 1), or "
            "run the service with MOHE_EXIF_ORIENTATION=sensor to measure them as stored",
            code="exif_orientation", status=422,
        )
    # The mode that will run and, for guided, the camera's band: the budget is checked
    # against what will run.
    plan = plan_frame(options, detector, width, height,
                      reducible=reducible and fmt == "jpeg", max_work_px=limits.max_work_px)
    work = plan.input
    if work.pixels > limits.max_work_px:
        raise PayloadTooLarge(
            f"a {width}×{height} frame in {work.mode} mode is {work.describe()} = "
            f"{work.pixels / 1e6:.1f} M detector input pixels; the limit is "
            f"{limits.max_work_px / 1e6:.1f} M (MOHE_MAX_WORK_MPX): send a smaller frame or "
            "use input_mode=tiles or fixed",
            code="over_work_budget",
        )
    return plan


def cap_objects(body: dict[str, Any], max_objects: int) -> int:
    """Keep the ``max_objects`` most confident objects of a result body, in their order.

    Returns how many were left out (also written to ``body["objects_omitted"]`` when > 0).
    """
    objects: list[dict[str, Any]] = body.get("objects", [])
    omitted = len(objects) - max_objects
    if omitted <= 0:
        return 0
    ranked = sorted(range(len(objects)), key=lambda i: -float(objects[i].get("confidence", 0)))
    keep = sorted(ranked[:max_objects])
    body["objects"] = [objects[i] for i in keep]
    body["objects_omitted"] = body.get("objects_omitted", 0) + omitted
    return omitted


def result_header(body: dict[str, Any], max_bytes: int) -> tuple[str, int]:
    """The X-Mohe-Result header value, at most ``max_bytes``: the least confident objects
    are left out (and counted in ``objects_omitted``) until it fits.

    Returns (header value, objects left out to make it fit).
    """
    text = orjson.dumps(body).decode()
    if len(text) <= max_bytes:
        return text, 0
    objects = body.get("objects", [])
    lo, hi = 0, len(objects)  # largest kept count that fits, by bisection
    fitted: dict[str, Any] = dict(body, objects=[])
    while lo < hi:
        mid = (lo + hi + 1) // 2
        trial = dict(body)
        cap_objects(trial, mid)
        if len(orjson.dumps(trial)) <= max_bytes:
            lo, fitted = mid, trial
        else:
            hi = mid - 1
    if lo == 0:
        fitted = dict(body, objects=[])
        fitted["objects_omitted"] = body.get("objects_omitted", 0) + len(objects)
    text = orjson.dumps(fitted).decode()
    return text, len(objects) - lo

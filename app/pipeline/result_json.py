"""The JSON bodies of the measurements: a FrameResult as /estimate, /stream and
`mohe estimate --json` write it, and given points' heights as POST /measure and
`mohe estimate --points --json` write them."""

from __future__ import annotations

from typing import Any

from app.geometry.henet import HeightEstimates
from app.pipeline.estimate import FrameResult
from app.pipeline.objects import measurement_rows, object_rows


def result_to_dict(result: FrameResult, *, model: str) -> dict[str, Any]:
    """The response body: camera, frame, objects[], counts, timings_ms, model, method.

    Heights are null where not measurable (outside the ROI, foot above the horizon, …) or
    implausible, with ``reason`` saying why; ``height_raw_m`` is the geometry's value before
    the plausibility check (equal to ``height_m`` for a plausible object); every number is
    in metres or pixels as its name says. ``label`` is the class the box's size and scores
    agree on; where the detector called it otherwise its class is ``detector_label``, and
    ``label_confidence`` is the label's posterior share. ``counts`` is the measured objects
    by class. With
    people=keypoints each object also says what it was ``measured_from`` (box or keypoints).
    """
    return {
        "camera": result.camera,
        "frame": {"width": result.width, "height": result.height},
        "objects": object_rows(result.objects),
        "counts": result.counts,
        "timings_ms": {k: round(v, 3) for k, v in result.timings_ms.items()},
        "model": model,
        "method": result.method,
    }


def points_to_dict(camera: str, heights: HeightEstimates) -> dict[str, Any]:
    """POST /measure's body (`app.schemas.MeasureResponse`): the camera, the method used
    and one object per head/foot pair, in order, with the measurement fields of an
    /estimate object, written alike."""
    return {"camera": camera, "method": heights.method, "objects": measurement_rows(heights)}

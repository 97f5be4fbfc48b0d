"""Zoom where the requested classes are small: guided mode runs the rows where the smallest
named class is under the detector's reliable size upscaled, and only there."""

from __future__ import annotations

import numpy as np
from scenes import scene_profile

from app.detection.detector import GUIDED_ZOOM, Detector
from app.pipeline.estimate import prepare_frame
from app.pipeline.guided import ZOOM_BUDGET_PX
from app.pipeline.options import EstimateOptions
from app.pipeline.plan import camera_regions, camera_zoom_regions, plan_image

W, H = 1280, 720


def _zoom(detector: Detector, classes: list[str] | None) -> np.ndarray | None:
    profile = scene_profile().model_copy(update={"classes": None})
    return camera_zoom_regions(profile, detector, classes, W, H)


def test_people_and_vehicles_pay_nothing_extra(detector: Detector) -> None:
    assert _zoom(detector, ["person", "car", "truck", "bus", "bicycle", "motorcycle"]) is None
    assert _zoom(detector, None) is None  # every class: the band as planned for people


def test_small_named_classes_get_upscaled_rows_within_the_budget(detector: Detector) -> None:
    zoom = _zoom(detector, ["person", "bottle", "sports ball"])
    assert zoom is not None and zoom.shape == (1, 4)
    x0, y0, x1, y1 = zoom[0].tolist()
    assert (x1 - x0) * (y1 - y0) * GUIDED_ZOOM**2 <= ZOOM_BUDGET_PX
    # Nearest rows first: a 0.14 m ball on this camera (1.5 m up, 4° down, f 1000 px)
    # reaches 32 px at about 4.4 m (foot row ~ 660) and 16 px at 8.8 m (row ~ 460).
    assert 600 <= y1 <= 720 and y0 >= 300
    profile = scene_profile().model_copy(update={"classes": None})
    band = camera_regions(profile, detector, W, H)
    plain = detector.plan(W, H, "guided", band)
    zoomed = detector.plan(W, H, "guided", band, zoom)
    stride = detector.info.stride  # each input is padded to the stride
    padded = [-(-round(side * GUIDED_ZOOM) // stride) * stride for side in (y1 - y0, x1 - x0)]
    assert zoomed.pixels - plain.pixels == padded[0] * padded[1]


def test_the_zoom_rows_run_upscaled_and_what_ran_is_reported(detector: Detector) -> None:
    profile = scene_profile().model_copy(update={"classes": None})
    frame = np.full((H, W, 3), 120, np.uint8)
    options = EstimateOptions(classes=["sports ball"])
    job = prepare_frame(frame, plan_image(frame, profile, detector, options), detector)
    zoom = camera_zoom_regions(profile, detector, options.classes, W, H)
    assert zoom is not None
    x0, y0, x1, y1 = zoom[0].tolist()
    shapes = [i.tensor.shape[2:] for i in job.prepared.inputs]
    stride = detector.info.stride
    assert (-(-round((y1 - y0) * GUIDED_ZOOM) // stride) * stride,
            -(-round((x1 - x0) * GUIDED_ZOOM) // stride) * stride) in shapes
    assert job.prepared.grid is not None
    assert zoom[0].tolist() in job.prepared.grid.xyxy_px.tolist()
    people = prepare_frame(
        frame, plan_image(frame, profile, detector, EstimateOptions(classes=["person"])), detector)
    assert len(people.prepared.inputs) == len(job.prepared.inputs) - 1

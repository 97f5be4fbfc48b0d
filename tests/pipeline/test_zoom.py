"""Zoom where the requested classes are small: guided mode runs each row where the smallest
named class is under the detector's reliable size at the least zoom that brings it there,
nearest rows first within the work limit, and a camera of people and vehicles pays nothing."""

from __future__ import annotations

import numpy as np
import pytest
from scenes import scene_profile

from app.core.config import get_settings
from app.detection.detector import RELIABLE_HEIGHT_PX, Detector
from app.geometry.henet import estimate_heights_from_points
from app.pipeline.estimate import prepare_frame
from app.pipeline.guided import typical_height_m, zoom_regions
from app.pipeline.options import EstimateOptions
from app.pipeline.plan import camera_regions, camera_zoom_regions, plan_image

W, H = 1280, 720
BALL_M = typical_height_m(0.05, 0.4)  # the smallest of person, bottle, sports ball


def _zoom(detector: Detector, classes: list[str] | None) -> np.ndarray | None:
    profile = scene_profile().model_copy(update={"classes": None})
    return camera_zoom_regions(profile, detector, classes, W, H)


def _metres_of(px: float, foot_row: float) -> float:
    """The height of a ``px`` tall box standing at ``foot_row`` mid-frame on the scene
    camera."""
    geometry = scene_profile().geometry()
    foot = np.array([[W / 2, foot_row]])
    return float(estimate_heights_from_points(foot, foot - [0.0, px], geometry,
                                              sigma_px=0.0).height_m[0])


def test_people_and_vehicles_pay_nothing_extra(detector: Detector) -> None:
    assert _zoom(detector, ["person", "car", "truck", "bus", "bicycle", "motorcycle"]) is None
    assert _zoom(detector, None) is None  # every class: the band as planned for people


def test_each_row_runs_at_the_least_zoom_that_shows_the_smallest_class(
    detector: Detector,
) -> None:
    zoom = _zoom(detector, ["person", "bottle", "sports ball"])
    assert zoom is not None and zoom.shape[1] == 5
    assert zoom[:, 4].tolist() == [1, 2]
    # Nearest rows first: each zoom's nearest foot row lies above the one before.
    assert (np.diff(zoom[:, 3]) < 0).all()
    for x0, _y0, x1, y1, factor in zoom.tolist():
        assert (x0, x1) == (0, W)
        nearest = y1 - 9  # a foot sample (8 px grid) of the region's lowest feet
        if factor > 1:  # a typical ball there is under the reliable size a zoom lower
            assert _metres_of(RELIABLE_HEIGHT_PX / (factor - 1), nearest) > BALL_M
        # and reaches it at this zoom
        assert _metres_of(RELIABLE_HEIGHT_PX / factor, nearest) <= BALL_M * 1.05
    # A 0.14 m ball 12 m ahead (foot row ~ 415) runs at 2x.
    assert any(f == 2 and y0 < 415 < y1 for _, y0, _, y1, f in zoom.tolist())
    # With a 3x zoom allowed, the farthest of those rows run at 3x, above the 2x ones.
    geometry = scene_profile().geometry()
    three = zoom_regions(geometry, W, H, BALL_M, model_px=416, factors=(2, 3))
    assert three[:, 4].tolist() == [1, 2, 3] and three[2, 3] < three[1, 3]
    assert _metres_of(RELIABLE_HEIGHT_PX / 2, three[2, 3] - 9) > BALL_M


def test_the_zoom_stays_within_the_work_limit_and_keeps_the_nearest_rows(
    detector: Detector,
) -> None:
    profile = scene_profile().model_copy(update={"classes": None})
    classes = ["person", "cup", "bottle", "sports ball", "chair"]
    zoom = camera_zoom_regions(profile, detector, classes, W, H)
    band = camera_regions(profile, detector, W, H)
    assert zoom is not None
    assert detector.plan(W, H, "guided", band, zoom).pixels <= get_settings().max_work_px
    geometry = profile.geometry()
    whole = zoom_regions(geometry, W, H, 0.12, model_px=416, budget_px=10**9)
    tight = zoom_regions(geometry, W, H, 0.12, model_px=416, budget_px=1_500_000)
    assert len(tight) < len(whole) or (tight[-1, 1] > whole[-1, 1])
    assert tight[0].tolist() == whole[0].tolist()  # the nearest rows are kept whole
    with pytest.raises(ValueError, match="zoom factors"):
        detector.plan(W, H, "guided", band, np.array([[0, 400, W, 500, 0]]))


def test_the_zoom_rows_run_upscaled_and_what_ran_is_reported(detector: Detector) -> None:
    profile = scene_profile().model_copy(update={"classes": None})
    frame = np.full((H, W, 3), 120, np.uint8)
    options = EstimateOptions(classes=["sports ball"])
    job = prepare_frame(frame, plan_image(frame, profile, detector, options), detector)
    zoom = camera_zoom_regions(profile, detector, options.classes, W, H)
    assert zoom is not None
    shapes = [i.tensor.shape[2:] for i in job.prepared.inputs]
    stride = detector.info.stride
    assert job.prepared.grid is not None
    for x0, y0, x1, y1, factor in zoom.tolist():
        assert (-(-round((y1 - y0) * factor) // stride) * stride,
                -(-round((x1 - x0) * factor) // stride) * stride) in shapes
        assert [x0, y0, x1, y1] in job.prepared.grid.xyxy_px.tolist()
    people = prepare_frame(
        frame, plan_image(frame, profile, detector, EstimateOptions(classes=["person"])), detector)
    assert len(people.prepared.inputs) == len(job.prepared.inputs) - len(zoom)


def test_a_service_with_a_smaller_work_limit_zooms_less_instead_of_refusing_the_frame(
    detector: Detector,
) -> None:
    """The zoom fits the limit the service admits frames with, not only the environment's
    MOHE_MAX_WORK_MPX: a frame that would be refused as over the budget is admitted with
    fewer zoomed rows, the nearest kept."""
    from app.pipeline.admit import FrameLimits, admit
    from app.pipeline.decode import ImageHeader
    from app.pipeline.plan import frame_options

    profile = scene_profile().model_copy(update={"classes": None})
    options = frame_options(profile, EstimateOptions(classes=["person", "sports ball"]),
                            detector.class_names)
    header = ImageHeader("jpeg", W, H)
    roomy = admit(header, options, detector, FrameLimits(10**9, 10**9))
    band = detector.plan(W, H, "guided", camera_regions(profile, detector, W, H)).pixels
    assert roomy.zoom is not None and roomy.input.pixels > band
    limit = band + (roomy.input.pixels - band) // 2
    tight = admit(header, options, detector, FrameLimits(10**9, limit))
    assert tight.input.pixels <= limit
    assert tight.zoom is not None and tight.zoom[0].tolist() == roomy.zoom[0].tolist()

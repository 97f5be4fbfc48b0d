"""One plan per frame: the options settled and the detector input laid out once, at
admission, and the same plan carried through decode, prepare, detect and measure, on the
synchronous and the service's path alike; the stream a frame belongs to named by its caller."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import pytest
from scenes import render_person, scene_profile
from support import StandInDetector, make_settings

from app.core.errors import InvalidOption
from app.detection.detector import Detector, InputPlan, PreparedFrame
from app.events.hub import EventHub
from app.events.recorder import EventRecorder
from app.pipeline.options import EstimateOptions
from app.pipeline.plan import fit_geometry, frame_options
from app.pipeline.points import measure_points
from app.pipeline.service import MeasureService


class CountingDetector(StandInDetector):
    """The real detector, counting the plans made and the plans ``prepare`` was handed."""

    def __init__(self, inner: Detector) -> None:
        super().__init__(inner)
        self.planned: list[InputPlan] = []
        self.given: list[InputPlan | None] = []

    def plan(self, width: int, height: int, input_mode: str | None = None,
             regions: npt.ArrayLike | None = None, *args: Any) -> InputPlan:
        planned = self.inner.plan(width, height, input_mode, regions, *args)
        self.planned.append(planned)
        return planned

    def prepare(self, image_bgr: npt.NDArray[np.uint8], *, input_mode: str | None = None,
                conf: float | None = None, regions: npt.ArrayLike | None = None,
                plan: InputPlan | None = None, **kw: Any) -> PreparedFrame:
        self.given.append(plan)
        return self.inner.prepare(image_bgr, input_mode=input_mode, conf=conf,
                                  regions=regions, plan=plan, **kw)


@pytest.fixture
def counting(detector: Detector) -> CountingDetector:
    return CountingDetector(detector)


@pytest.fixture
def service(calibrations: Path, counting: CountingDetector) -> MeasureService:
    svc = MeasureService(make_settings(calibrations), loader=lambda spec, s: counting)
    svc.load()
    return svc


@pytest.fixture(scope="module")
def jpeg() -> bytes:
    frame = render_person(scene_profile(), distance_m=7.0, height_m=1.75)
    return cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()


@pytest.mark.parametrize("mode", ["guided", "fixed", "tiles"])
def test_each_frame_is_planned_once_and_prepared_from_that_plan(
    service: MeasureService, counting: CountingDetector, jpeg: bytes, mode: str
) -> None:
    options = EstimateOptions(input_mode=mode)
    entry = service.lookup("scene")
    ran = asyncio.run(service.run_async(jpeg, entry, options)).result
    assert len(counting.planned) == 1 and counting.given == counting.planned
    synchronous = service.run(jpeg, "scene", options).result
    assert len(counting.planned) == 2 and counting.given == counting.planned
    assert counting.given[1] is counting.planned[1]
    assert np.array_equal(ran.detections.xyxy, synchronous.detections.xyxy)
    assert np.array_equal(ran.heights.height_m, synchronous.heights.height_m, equal_nan=True)


def test_settled_options_are_the_request_else_the_profile(detector: Detector) -> None:
    profile = scene_profile().model_copy(update={"classes": ["person"], "confidence": 0.4,
                                                 "sigma_px": 2.0})
    plain = frame_options(profile, EstimateOptions(), detector.class_names)
    assert (plain.conf, plain.classes, plain.sigma_px, plain.input_mode) == (
        0.4, ("person",), 2.0, "guided")
    asked = frame_options(profile, EstimateOptions(conf=0.1, classes=["car"], sigma_px=0.5,
                                                   input_mode="fixed"), detector.class_names)
    assert (asked.conf, asked.classes, asked.sigma_px, asked.input_mode) == (
        0.1, ("car",), 0.5, "fixed")
    assert asked.class_ids is not None and asked.class_ids.tolist() == [
        detector.class_names.index("car")]


def test_a_frame_that_does_not_fit_the_camera_is_refused_alike_everywhere(
    service: MeasureService, detector: Detector
) -> None:
    profile = scene_profile()
    message = "frame size does not fit camera 'scene'"
    with pytest.raises(InvalidOption, match=message):
        fit_geometry(profile, 1000, 1000)
    with pytest.raises(InvalidOption, match=message):
        service.run(np.zeros((1000, 1000, 3), np.uint8), "scene")
    with pytest.raises(InvalidOption, match=message):
        measure_points(profile, [[640.0, 300.0]], [[640.0, 500.0]], frame_size=(1000, 1000))


def test_the_stream_a_frame_belongs_to_reaches_the_events(service: MeasureService) -> None:
    hub = EventHub(16)
    recorder = EventRecorder(hub)
    service.add_listener(recorder.listener)
    seen: list[dict[str, Any]] = []
    hub.add_sink(seen.append)  # no loop bound: events fan out on the publishing thread
    tracker = recorder.wrap(service.new_tracker(service.lookup("scene")), "scene", "door-1")
    frame = render_person(scene_profile(), distance_m=6.0, height_m=1.8)
    service.run(frame, "scene", tracker=tracker, stream="door-1")
    service.run(frame, "scene")  # a lone frame on the same thread, then one of the stream
    service.run(frame, "scene", tracker=tracker, stream="door-1")
    frames = [e["stream"] for e in seen if e["type"] == "frame"]
    assert frames == ["door-1", "estimate", "door-1"]

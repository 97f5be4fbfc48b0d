"""MeasureService: the one frame path (real detector on rendered scenes of known height),
camera loading and reloading, ad-hoc profiles, listeners, and the defects it fixed."""

from __future__ import annotations

import asyncio
import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
from scenes import render_person, scene_profile
from support import KITTI, REPO, make_settings

from app.camera.store import save_profile
from app.core.errors import InvalidOption
from app.detection.detector import Detector
from app.evaluation.runner import frame_profile, object_frames
from app.pipeline.annotate import draw_result
from app.pipeline.options import EstimateOptions
from app.pipeline.service import MeasureService


@pytest.fixture
def service(calibrations: Path, detector: Detector) -> MeasureService:
    svc = MeasureService(make_settings(calibrations), loader=lambda spec, s: detector)
    svc.load()
    return svc


@pytest.mark.parametrize("pitch_deg", [0.0, 8.0])
def test_known_height_level_and_pitched(service: MeasureService, pitch_deg: float) -> None:
    profile = scene_profile(pitch_deg)
    frame = render_person(profile, distance_m=6.0, height_m=1.8, lateral_m=-1.0)
    vertical = service.run(frame, profile, EstimateOptions(method="vertical")).result
    mohe = service.run(frame, profile, EstimateOptions(method="mohe")).result
    best = int(np.argmax(vertical.detections.confidence))
    assert vertical.detections.labels[best] == "person"
    assert vertical.heights.height_m[best] == pytest.approx(1.8, rel=0.05)
    assert vertical.heights.distance_m[best] == pytest.approx(6.0, rel=0.05)
    gap = abs(mohe.heights.height_m[best] - vertical.heights.height_m[best])
    if pitch_deg == 0.0:
        # Level camera: the paper's same-depth formula is exact, the two methods agree.
        assert gap < 1e-9
    else:
        # Pitched: the same-depth assumption parts from the exact height by centimetres.
        assert 0.005 < gap < 0.15


def test_empty_frame_gives_no_objects(service: MeasureService) -> None:
    blank = np.full((720, 1280, 3), 127, np.uint8)
    result = service.run(blank, "scene").result
    assert len(result.detections) == 0 and result.heights.height_m.shape == (0,)
    assert result.timings_ms["total"] >= result.timings_ms["inference"] > 0


def test_bytes_and_array_give_the_same_heights_and_count(service: MeasureService) -> None:
    profile = scene_profile()
    frame = render_person(profile, distance_m=7.0, height_m=1.75)
    png = cv2.imencode(".png", frame)[1].tobytes()
    from_bytes = service.run(png, "scene")
    from_array = service.run(frame, "scene")
    assert from_bytes.body["objects"] == from_array.body["objects"]
    assert from_bytes.result.timings_ms["decode"] > 0
    entry = service.cameras["scene"]
    assert entry.frames_processed == 2 and entry.latest == from_array.body


def test_scaled_frame_draws_the_roi_it_was_measured_with(service: MeasureService) -> None:
    # A 640×360 frame of the 1280×720 paper camera: the ROI that decides in_roi and the
    # one drawn on the annotated frame are both the scaled one.
    small = np.full((360, 640, 3), 90, np.uint8)
    result = service.run(small, "mohe-paper-00").result
    full = service.cameras["mohe-paper-00"].profile
    assert full is not None and full.roi is not None
    assert result.geometry.image_size == (640, 360)
    # (pixel-centre convention: x_small = (x + 0.5) / 2 - 0.5)
    np.testing.assert_allclose(result.geometry.roi, (np.array(full.roi) + 0.5) / 2.0 - 0.5)
    drawn = draw_result(result)
    assert drawn.shape == small.shape
    # The ROI outline lies where the scaled polygon is, not off the frame.
    changed = np.any(drawn != small, axis=2)
    ys, xs = np.nonzero(changed)
    assert xs.max() < 640 and ys.max() < 360
    corner = np.round(result.geometry.roi[0]).astype(int)
    x, y = np.clip(corner, [2, 2], [637, 357])
    assert changed[y - 2 : y + 3, x - 2 : x + 3].any()


def test_vertical_on_a_free_homography_is_refused_naming_the_ground(
    service: MeasureService,
) -> None:
    with pytest.raises(InvalidOption) as caught:
        service.run(np.zeros((720, 1280, 3), np.uint8), "mohe-paper-00",
                    EstimateOptions(method="vertical"))
    assert caught.value.status == 422
    assert "homography" in caught.value.detail and "auto, mohe" in caught.value.detail


def test_a_profile_file_path_is_a_camera(service: MeasureService) -> None:
    path = REPO / "calibrations" / "mohe-paper-01.json"
    measured = service.run(np.zeros((720, 1280, 3), np.uint8), str(path))
    assert measured.body["camera"] == "mohe-paper-01"
    assert "mohe-paper-01" not in service.cameras  # ad hoc: not registered, not counted


def test_listeners_hear_every_registered_frame(service: MeasureService) -> None:
    heard: list[tuple[str, int]] = []
    service.add_listener(lambda entry, m: heard.append((entry.id, len(m.body["objects"]))))
    service.run(np.zeros((720, 1280, 3), np.uint8), "scene")
    service.run(np.zeros((720, 1280, 3), np.uint8), scene_profile())  # ad hoc: not heard
    assert heard == [("scene", 0)]


def test_reload_adds_changes_removes_and_keeps_a_good_profile(
    service: MeasureService, calibrations: Path, caplog: pytest.LogCaptureFixture
) -> None:
    service.run(np.zeros((720, 1280, 3), np.uint8), "scene")
    save_profile(scene_profile(pitch_deg=5.0), calibrations / "scene.json")
    (calibrations / "mohe-paper-00.json").unlink()
    save_profile(scene_profile(), calibrations / "gate.json")
    report = service.reload()
    assert report.added == ("gate",) and report.changed == ("scene",)
    assert report.removed == ("mohe-paper-00",)
    assert service.cameras["scene"].frames_processed == 1  # counters survive a change
    # A file that stops loading keeps the camera on its last good profile.
    (calibrations / "gate.json").write_text(json.dumps({"image_size": [640, 480]}))
    with caplog.at_level(logging.WARNING, logger="mohe"):
        report = service.reload()
    assert service.cameras["gate"].profile is not None
    assert "gate" in report.errors and "intrinsics" in report.errors["gate"]


def test_load_summary_counts_every_file_and_names_the_broken_one(
    calibrations: Path, detector: Detector
) -> None:
    (calibrations / "broken.json").write_text(json.dumps(
        {"image_size": [640, 480], "intrinsics": {"fx": 500, "fy": 500, "cx": 320, "cy": 240},
         "ground": {"mount": {"height_m": -1}}}
    ))
    svc = MeasureService(make_settings(calibrations), loader=lambda spec, s: detector)
    summary = svc.load().summary()
    assert summary.startswith("3 cameras, 1 in error: broken: ground.mount.height_m")
    assert "errors.pydantic.dev" not in summary


@pytest.mark.kitti
@pytest.mark.skipif(not (REPO / "models/movenet-lightning/movenet-lightning.onnx").is_file(),
                    reason="no MoveNet model (mohe models fetch)")
def test_keypoints_are_the_same_in_run_and_run_async(service: MeasureService) -> None:
    if not (KITTI / "object" / "image_2").is_dir():
        pytest.skip(f"no KITTI object data at {KITTI}")
    frame = object_frames(KITTI / "object")[0]
    entry = service.resolve(frame_profile(frame, frame.plane_cam0))
    data = frame.image_path.read_bytes()
    options = EstimateOptions(people="keypoints", classes=("person",))
    sync = service.run(data, entry, options).body
    async_ = asyncio.run(service.run_async(data, entry, options)).body
    assert [o["measured_from"] for o in sync["objects"]] == \
        [o["measured_from"] for o in async_["objects"]]
    assert "keypoints" in [o["measured_from"] for o in sync["objects"]]
    assert [o["height_m"] for o in sync["objects"]] == [o["height_m"] for o in async_["objects"]]
    assert sync["timings_ms"]["pose"] > 0 and async_["timings_ms"]["pose"] > 0
    service.close()

"""Fixed mode decodes a JPEG at reduced size (libjpeg's DCT scaling) and measures in the full
frame's pixels; every mode or request that looks at full resolution decodes it whole."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from scenes import render_person, scene_profile
from support import make_settings

from app.api.latest_frames import LatestFrames
from app.core.errors import ImageError, InvalidOption
from app.detection.boxes import box_iou
from app.detection.detector import Detector
from app.pipeline.decode import decode_image
from app.pipeline.options import EstimateOptions
from app.pipeline.service import MeasureService

FIXED = EstimateOptions(input_mode="fixed")


@pytest.fixture(scope="module")
def jpeg() -> bytes:
    """A 1280x720 frame of the scene camera, a 1.75 m person 7 m ahead, as a camera's JPEG."""
    frame = render_person(scene_profile(), distance_m=7.0, height_m=1.75)
    return cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()


@pytest.fixture
def service(calibrations: Path, detector: Detector) -> MeasureService:
    svc = MeasureService(make_settings(calibrations), loader=lambda spec, s: detector)
    svc.load()
    return svc


def test_a_jpeg_decodes_at_the_smallest_dct_scale_that_covers_the_target(jpeg: bytes) -> None:
    full = decode_image(jpeg, max_pixels=10**7)
    reduced = decode_image(jpeg, max_pixels=10**7, reduce_to=(416, 234))
    # 3/8 of 1280x720 is 480x270, the first M/8 at least 416x234 (2/8 would be 320x180).
    assert full.scale == 1.0 and reduced.scale == 3 / 8
    assert reduced.bgr.shape == (270, 480, 3)
    # The same picture: within a few grey levels of the full decode shrunk by area.
    shrunk = cv2.resize(full.bgr, (480, 270), interpolation=cv2.INTER_AREA)
    assert np.abs(reduced.bgr.astype(int) - shrunk.astype(int)).mean() < 3.0
    assert reduced.reduced == (3 / 8, 1280, 720) and full.reduced is None
    # A KITTI-sized frame: libjpeg rounds the partial last block up (1242 * 3/8 = 465.75 ->
    # 466 px), and the stored size stays the header's, not the decoded size over the scale.
    kitti = cv2.imencode(".jpg", cv2.resize(full.bgr, (1242, 375)))[1].tobytes()
    odd = decode_image(kitti, max_pixels=10**7, reduce_to=(416, 126))
    assert odd.bgr.shape[:2] == (141, 466) and odd.reduced == (3 / 8, 1242, 375)
    # A target as large as the frame, or a format without DCT scaling, decodes whole.
    assert decode_image(jpeg, max_pixels=10**7, reduce_to=(1280, 720)).scale == 1.0
    png = cv2.imencode(".png", full.bgr)[1].tobytes()
    as_png = decode_image(png, max_pixels=10**7, reduce_to=(416, 234))
    assert as_png.scale == 1.0 and as_png.bgr.shape == (720, 1280, 3)


def test_a_corrupt_scan_is_refused_at_reduced_size_too(jpeg: bytes) -> None:
    data = bytearray(jpeg)
    middle = len(data) // 2
    data[middle : middle + 2] = b"\xff\xd3"  # a restart marker inside the entropy-coded data
    with pytest.raises(ImageError, match="jpeg image is corrupt") as info:
        decode_image(bytes(data), max_pixels=10**7, reduce_to=(416, 234))
    assert info.value.status == 400


def test_fixed_mode_measures_from_the_reduced_decode_in_full_frame_px(
    service: MeasureService, jpeg: bytes
) -> None:
    profile = scene_profile()
    reduced = service.run(jpeg, profile, FIXED).result
    # Annotating needs the full picture: the same request then decodes it whole.
    whole = service.run(jpeg, profile, FIXED, annotate=True).result
    assert reduced.image_bgr is not None and reduced.image_bgr.shape == (270, 480, 3)
    assert whole.image_bgr is not None and whole.image_bgr.shape == (720, 1280, 3)
    assert (reduced.width, reduced.height) == (whole.width, whole.height) == (1280, 720)
    a, b = (int(np.argmax(r.detections.confidence)) for r in (reduced, whole))
    assert reduced.detections.labels[a] == whole.detections.labels[b] == "person"
    # The box is in frame px (not the 480x270 decode's), where the full decode puts it.
    assert box_iou(reduced.detections.xyxy[a][None], whole.detections.xyxy[b][None])[0, 0] > 0.9
    assert reduced.heights.height_m[a] == pytest.approx(1.75, rel=0.06)
    assert reduced.heights.height_m[a] == pytest.approx(whole.heights.height_m[b], rel=0.03)
    # The default mode reads native-resolution pixels: always a whole decode.
    guided = service.run(jpeg, profile, EstimateOptions()).result
    assert guided.image_bgr is not None and guided.image_bgr.shape == (720, 1280, 3)


def test_people_from_keypoints_crop_a_whole_decode(service: MeasureService, jpeg: bytes) -> None:
    keypoints = EstimateOptions(input_mode="fixed", people="keypoints")
    try:
        service.check(service.resolve(scene_profile()), keypoints)
    except InvalidOption as exc:
        pytest.skip(f"no pose model: {exc.detail}")
    people = service.run(jpeg, scene_profile(), keypoints).result
    assert people.image_bgr is not None and people.image_bgr.shape == (720, 1280, 3)
    assert people.keypoints_used is not None and "pose" in people.timings_ms


def test_the_dashboard_frame_of_a_reduced_decode_is_at_the_cameras_size(
    service: MeasureService, jpeg: bytes
) -> None:
    measured = service.run(jpeg, "scene", FIXED)
    assert measured.result.image_bgr is not None
    assert measured.result.image_bgr.shape[:2] == (270, 480)
    latest = LatestFrames()
    latest(service.cameras["scene"], measured)
    for annotated in (False, True):
        got = latest.jpeg("scene", annotated=annotated)
        assert got is not None
        picture = cv2.imdecode(np.frombuffer(got[0], np.uint8), cv2.IMREAD_COLOR)
        assert picture.shape == (720, 1280, 3)
    # The annotated one has the person's box drawn where the frame px say.
    drawn = cv2.imdecode(np.frombuffer(latest.jpeg("scene", annotated=True)[0], np.uint8),
                         cv2.IMREAD_COLOR)
    raw = cv2.imdecode(np.frombuffer(latest.jpeg("scene", annotated=False)[0], np.uint8),
                       cv2.IMREAD_COLOR)
    best = int(np.argmax(measured.result.detections.confidence))
    x1, y1, _, y2 = np.round(measured.result.detections.xyxy[best]).astype(int)
    edge = np.abs(drawn[y1:y2, x1 - 1 : x1 + 2].astype(int) - raw[y1:y2, x1 - 1 : x1 + 2])
    assert edge.max() > 100

"""Admission from the header: what each format says about itself, the checks' order, and the
caps on what a result may carry."""

from __future__ import annotations

import struct

import cv2
import numpy as np
import orjson
import pytest
from hostile import bmp_core, jpeg_with_orientation, png_claiming, png_with_orientation
from scenes import encode, scene_profile

from app.core.errors import ImageError, InvalidOption, PayloadTooLarge
from app.detection.detector import Detector
from app.pipeline.admit import FrameLimits, admit, cap_objects, result_header
from app.pipeline.decode import ImageHeader, decode_image, read_header
from app.pipeline.options import EstimateOptions
from app.pipeline.plan import FramePlan, camera_regions, frame_options

FRAME = cv2.GaussianBlur(
    np.random.default_rng(5).integers(0, 255, (90, 160, 3), dtype=np.uint8), (5, 5), 0
)
LIMITS = FrameLimits(max_pixels=50_000_000, max_work_px=2_000_000)


def webp_with_orientation(orientation: int) -> bytes:
    """A VP8X WebP header (EXIF flag set) followed by an EXIF chunk; no image data."""
    entry = struct.pack("<HHIH2x", 0x0112, 3, 1, orientation)
    tiff = b"II*\x00" + struct.pack("<IH", 8, 1) + entry + b"\x00" * 4
    vp8x = bytes([0x08, 0, 0, 0]) + (159).to_bytes(3, "little") + (89).to_bytes(3, "little")
    chunks = b"VP8X" + struct.pack("<I", len(vp8x)) + vp8x
    chunks += b"EXIF" + struct.pack("<I", len(tiff)) + tiff
    body = b"WEBP" + chunks
    return b"RIFF" + struct.pack("<I", len(body)) + body


@pytest.mark.parametrize("orientation", range(1, 9))
def test_every_format_reports_its_orientation(orientation: int) -> None:
    jpeg = jpeg_with_orientation(encode(FRAME), orientation)
    png = png_with_orientation(encode(FRAME, ".png"), orientation)
    for data, fmt in ((jpeg, "jpeg"), (png, "png"), (webp_with_orientation(orientation), "webp")):
        assert read_header(data) == ImageHeader(fmt, 160, 90, orientation)


def test_untagged_frames_have_no_orientation() -> None:
    for ext in (".jpg", ".png", ".bmp", ".webp"):
        assert read_header(encode(FRAME, ext)).orientation is None


@pytest.mark.parametrize("orientation", [3, 6, 8])
def test_decoding_never_turns_the_pixels(orientation: int) -> None:
    # OpenCV turns a tagged JPEG by default: 6 and 8 came out 90×160 (a "size" error),
    # 3 upside down (a wrong height). Decoded as stored, it is the untagged frame.
    plain = decode_image(encode(FRAME), max_pixels=10**8).bgr
    tagged = decode_image(jpeg_with_orientation(encode(FRAME), orientation), max_pixels=10**8)
    assert tagged.bgr.shape == (90, 160, 3) and np.array_equal(tagged.bgr, plain)


def test_os2_and_windows_bmp_headers() -> None:
    core = bmp_core(FRAME)
    assert read_header(core) == ImageHeader("bmp", 160, 90)
    assert np.array_equal(decode_image(core, max_pixels=10**8).bgr, FRAME)
    unknown = core[:14] + struct.pack("<I", 77) + core[18:]
    with pytest.raises(ImageError, match="77 bytes"):
        read_header(unknown)


def test_a_jpeg_of_endless_segments_is_refused() -> None:
    jpeg = encode(FRAME)
    padding = b"\xff\xfe\x00\x02" * 300  # 300 empty comment segments before the frame
    with pytest.raises(ImageError, match="more than 256 marker segments"):
        read_header(jpeg[:2] + padding + jpeg[2:])


def _admit(data: bytes, detector: Detector, **options: object) -> FramePlan:
    settled = frame_options(scene_profile(), EstimateOptions(**options),  # type: ignore[arg-type]
                            detector.class_names)
    return admit(read_header(data), settled, detector, LIMITS)


def test_checks_run_cheapest_first(detector: Detector) -> None:
    with pytest.raises(ImageError) as small:  # small and out of aspect: small is named
        _admit(png_claiming(20, 2000), detector)
    assert small.value.code == "image_too_small"
    with pytest.raises(PayloadTooLarge) as big:  # huge and out of aspect: pixels named
        _admit(png_claiming(100_000, 1_000), detector)
    assert big.value.code == "too_many_pixels"
    tagged = png_with_orientation(png_claiming(1000, 1000), 6)
    with pytest.raises(ImageError) as turned:  # turned and out of aspect: orientation
        _admit(tagged, detector)
    assert turned.value.code == "exif_orientation" and turned.value.status == 422
    with pytest.raises(InvalidOption, match="aspect ratio"):
        _admit(png_claiming(1000, 1000), detector)
    with pytest.raises(PayloadTooLarge) as work:
        _admit(png_claiming(1920, 1080), detector, input_mode="native")
    assert work.value.code == "over_work_budget"
    plan = _admit(png_claiming(1920, 1080), detector, input_mode="tiles").input
    assert plan.pixels <= LIMITS.max_work_px


def test_the_budget_plans_the_mode_that_runs(detector: Detector) -> None:
    # The detector's own default is tiles; a request and profile naming no mode run the
    # service's default (guided), and the work budget is checked against that: the band
    # the camera calls for and the whole-frame pass, exactly the inputs prepare() builds.
    profile, options = scene_profile(), EstimateOptions()
    settled = frame_options(profile, options, detector.class_names)
    assert detector.input_mode != settled.input_mode == "guided"
    plan = _admit(png_claiming(1920, 1080), detector).input
    assert plan.mode == "guided"
    frame = cv2.resize(FRAME, (1920, 1080))
    regions = camera_regions(profile, detector, 1920, 1080)
    assert len(regions) == 1  # the scene camera has a band of far ground
    job = detector.prepare(frame, input_mode="guided", regions=regions)
    ran = tuple(item.tensor.shape[2:] for item in job.inputs)
    job.release(detector._pool)
    assert plan.shapes == ran and len(ran) == 2
    assert plan.pixels == sum(h * w for h, w in ran)
    assert plan.pixels <= detector.plan(1920, 1080, "tiles").pixels
    assert _admit(png_claiming(1920, 1080), detector, input_mode="fixed").mode == "fixed"


def test_sensor_policy_admits_tagged_frames(detector: Detector) -> None:
    sensor = FrameLimits(50_000_000, 2_000_000, exif_orientation="sensor")
    header = read_header(jpeg_with_orientation(encode(FRAME), 6))
    settled = frame_options(scene_profile(), EstimateOptions(), detector.class_names)
    assert admit(header, settled, detector, sensor).input.batch >= 1


def _body(n: int) -> dict[str, object]:
    objects = [{"label": "person", "confidence": round(0.01 * (k % 97), 2), "height_m": 1.7,
                "box": [k, k, k + 10, k + 20]} for k in range(n)]
    return {"camera": "scene", "objects": objects}


def test_cap_objects_keeps_the_most_confident_in_order() -> None:
    body = _body(300)
    assert cap_objects(body, 100) == 200
    kept = body["objects"]
    assert isinstance(kept, list) and len(kept) == 100 and body["objects_omitted"] == 200
    lowest_kept = min(o["confidence"] for o in kept)
    dropped = [o for o in _body(300)["objects"] if o not in kept]  # type: ignore[union-attr]
    assert all(o["confidence"] <= lowest_kept for o in dropped)
    boxes = [o["box"][0] for o in kept]
    assert boxes == sorted(boxes)  # the result's own order is kept
    assert cap_objects(_body(5), 100) == 0


@pytest.mark.parametrize("limit", [300, 2048, 10_000])
def test_result_header_fits_and_says_what_it_left_out(limit: int) -> None:
    body = _body(200)
    text, omitted = result_header(body, limit)
    assert len(text) <= limit
    parsed = orjson.loads(text)
    assert len(parsed["objects"]) + omitted == 200
    assert omitted == 0 or parsed["objects_omitted"] == omitted
    if omitted:  # it fits one object fewer than it could not: as many as fit
        assert len(orjson.dumps(_capped(body, len(parsed["objects"]) + 1))) > limit


def _capped(body: dict[str, object], n: int) -> dict[str, object]:
    trial = dict(body)
    cap_objects(trial, n)
    return trial

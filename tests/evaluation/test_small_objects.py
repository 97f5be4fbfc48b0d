"""Small objects on the ground: real photographed balls, cups, chairs and bottles placed at
known distances, on a car-park camera and through mohe-paper-01's own K, D and H."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
from support import one_at_a_time

from app.cli import main
from app.detection.boxes import box_iou
from app.detection.detector import Detector
from app.evaluation import gcompris_photos
from app.evaluation import small_objects as so
from app.evaluation.opencv_samples import fetch
from app.geometry.henet import estimate_heights
from app.pipeline.estimate import estimate_frame
from app.pipeline.options import EstimateOptions

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def samples() -> Path:
    with one_at_a_time("opencv-doc"):  # one download however many workers ask
        try:
            return fetch(REPO)
        except (RuntimeError, OSError, subprocess.SubprocessError) as exc:
            pytest.skip(f"OpenCV sample data (Debian opencv-doc) not available here: {exc}")


@pytest.fixture(scope="module")
def photos() -> Path:
    with one_at_a_time("gcompris-qt-data"):
        try:
            return gcompris_photos.fetch(REPO)
        except (RuntimeError, OSError, subprocess.SubprocessError) as exc:
            pytest.skip(f"GCompris's photos (Debian gcompris-qt-data) not available here: {exc}")


def test_cutouts_are_real_photographs(samples: Path, photos: Path) -> None:
    for cut, least in ((so.sports_ball(samples), 0.5), (so.cup(), 0.5),
                       (so.bottle(samples), 0.5), (so.chair(photos), 0.2)):
        # A chair is mostly the air between its legs and slats; the others fill their box.
        assert cut.mask.shape == cut.bgr.shape[:2] and least < cut.mask.mean() < 1.0
        assert cut.bgr[cut.mask].std() > 15  # a photo's texture, not a flat drawing


def test_photos_come_with_their_licences(photos: Path) -> None:
    """The chair is a public-domain photo, and the package's list says so beside it."""
    listing = (photos / "README").read_text()
    entry = listing[: listing.index("chair.webp")].rsplit("Copyright:", 1)[1]
    assert "License: Public Domain" in entry and "commons.wikimedia.org" in entry
    assert so.chair(photos).bgr.shape[0] > 200


def test_scores_give_each_error_as_a_share_of_its_own_height() -> None:
    """A 40 cm chair measured 2 cm short and a 20 cm one 2 cm tall: 5 % and 10 %, 7.5 %."""
    truths = [so.Truth("chair", 0.4, 5.0, (0, 0, 40, 80)),
              so.Truth("chair", 0.2, 5.0, (100, 0, 120, 40))]
    boxes = np.array([[0, 0, 40, 80], [100, 0, 120, 40], [300, 0, 320, 40]], float)
    scores = so.score_frame(truths, ["chair", "chair", "chair"], boxes,
                            np.array([0.38, 0.22, 0.3]))
    chair = scores["chair"]
    assert chair.measured == 2 and chair.false_objects == 1
    assert chair.mae_cm == pytest.approx(2.0) and chair.mae_percent == pytest.approx(7.5)
    assert so.merge_scores([scores, scores])["chair"].mae_percent == pytest.approx(7.5)


def test_a_file_that_is_not_a_qt_resource_is_refused() -> None:
    with pytest.raises(ValueError, match="not a Qt resource file"):
        gcompris_photos.read_resources(b"PK\x03\x04 not an rcc", ["a.webp"])


def test_the_paper_camera_renders_through_its_own_lens_and_homography(
    samples: Path, photos: Path
) -> None:
    """Truth boxes of the recorded (distorted) frame, measured by the pipeline's geometry of
    mohe-paper-01, give back the heights and distances the objects were placed at."""
    profile = so.paper_profile(REPO)
    frame, truths = so.render_through_homography(profile,
                                                 so.scene_objects(samples, photos))
    assert frame.shape == (720, 1280, 3) and len(truths) >= 16
    assert {t.label for t in truths} == {"person", "sports ball", "cup", "chair", "bottle"}
    est = estimate_heights(np.array([t.box for t in truths]), profile.geometry(),
                           method="mohe")
    placed = np.array([t.height_m for t in truths])
    np.testing.assert_allclose(est.height_m, placed, rtol=0.06)
    np.testing.assert_allclose(est.distance_m, [t.distance_m for t in truths], rtol=0.05)


@pytest.mark.parametrize("camera", ["carpark", "mohe-paper-01"])
def test_balls_on_the_ground_are_measured_and_held_ones_are_not(
    samples: Path, photos: Path, detector: Detector, camera: str
) -> None:
    scenes = [s for s in so.render_scenes(samples, REPO, photos) if s[0].id == camera]
    options = EstimateOptions(classes=list(so.SCENE_CLASSES))
    parts = []
    held_reasons = []
    for profile, frame, truths in scenes:
        result = estimate_frame(frame, profile, detector, options)
        for t in truths:
            if t.held:
                over = box_iou(result.detections.xyxy.astype(float), np.array([t.box]))[:, 0]
                held_reasons += [result.heights.reason[i] for i in np.flatnonzero(over > 0.3)]
        parts.append(so.score_frame(truths, result.detections.labels,
                                    result.detections.xyxy.astype(float),
                                    result.heights.height_m))
    scores = so.merge_scores(parts)
    ball, walker = scores["sports ball"], scores["person"]
    assert ball.recall >= 0.8
    assert ball.mae_cm <= 0.05 * 100 * so.BALL_HEIGHT_M
    assert walker.recall == 1.0 and walker.false_objects == 0
    assert sum(s.held_measured for s in scores.values()) == 0
    if camera == "carpark":  # the ball in the walker's hand is seen, and called held
        assert held_reasons and set(held_reasons) == {"held"}


@pytest.mark.parametrize("camera", ["carpark", "mohe-paper-01"])
def test_chairs_on_the_ground_are_measured_as_chairs_and_bottles_never_as_people(
    samples: Path, photos: Path, detector: Detector, camera: str
) -> None:
    """Chairs 5-15 m away are found (the far ones in guided mode's 2x rows) and measured
    as chairs near their height; a bottle the detector calls "person" (as NanoDet-m does
    with these 20 cm bottles) is no measured person."""
    options = EstimateOptions(classes=list(so.SCENE_CLASSES))
    parts = []
    for profile, frame, truths in so.render_scenes(samples, REPO, photos):
        if profile.id == camera:
            result = estimate_frame(frame, profile, detector, options)
            parts.append(so.score_frame(truths, result.detections.labels,
                                        result.detections.xyxy.astype(float),
                                        result.heights.height_m))
    scores = so.merge_scores(parts)
    chair = scores["chair"]
    assert chair.measured >= 7 and chair.false_objects == 0
    # Within the paper's own error for its 40 cm chair (+4.0 cm), each within 15 %: a box
    # may end at the rear legs, above the front leg's foot.
    assert chair.mae_cm <= 4.0
    assert max(abs(e) for e in chair.errors_cm) <= 0.15 * 100 * so.CHAIR_HEIGHT_M
    assert scores["bottle"].false_objects == 0 and scores["person"].false_objects == 0
    assert sum(s.held_measured for s in scores.values()) == 0


def test_eval_scene_prints_a_table_per_class(
    samples: Path, photos: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["eval", "scene", "--samples", str(samples), "--photos", str(photos)]) == 0
    out = capsys.readouterr().out
    assert "camera carpark" in out and "camera mohe-paper-01" in out
    assert "sports ball" in out and "MAE cm" in out and "held measured" in out
    assert "\nchair " in out and "\nbottle " in out and "MAE %" in out


@pytest.mark.parametrize("camera", ["carpark", "mohe-paper-01"])
def test_size_labels_turn_no_junk_into_measured_objects(
    samples: Path, photos: Path, detector: Detector, camera: str
) -> None:
    """The same boxes measured with the detector's labels alone (no runner-up classes)
    and with the size-aware labels: every object the runner-ups add is a real object
    standing there (a ball, or a cup the size of a ball), measured within 15 % of its
    height (a 2x view of a cup may box it without its saucer foot); nothing is measured
    where no object stands."""
    from app.detection.types import Detections
    from app.pipeline.estimate import measure

    options = EstimateOptions(classes=list(so.SCENE_CLASSES))
    right = wrong = 0
    for profile, frame, truths in so.render_scenes(samples, REPO, photos):
        if profile.id != camera:
            continue
        found = estimate_frame(frame, profile, detector, options).detector_detections
        alone = Detections(found.xyxy, found.confidence, found.class_id, found.class_names)
        width, height = frame.shape[1], frame.shape[0]
        own, size = (measure(boxes, profile, options, width=width, height=height)
                     for boxes in (alone, found))
        own_boxes = own.detections.xyxy[np.isfinite(own.heights.height_m)].astype(float)
        truth_boxes = np.array([t.box for t in truths], np.float64)
        for i in np.flatnonzero(np.isfinite(size.heights.height_m)).tolist():
            box = size.detections.xyxy[i : i + 1].astype(float)
            if len(own_boxes) and box_iou(box, own_boxes).max() > 0.99:
                continue
            over = box_iou(box, truth_boxes)[0]
            k = int(np.argmax(over))
            assert over[k] >= so.MATCH_IOU and not truths[k].held
            assert size.heights.height_m[i] == pytest.approx(truths[k].height_m, rel=0.15)
            right += size.detections.labels[i] == truths[k].label
            wrong += size.detections.labels[i] != truths[k].label
    # Mostly the object's own class; the rest cups the detector scores as balls.
    assert wrong <= 3 and right > wrong

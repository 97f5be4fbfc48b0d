"""Matching detector boxes to KITTI labels: class families, IoU threshold, riders."""

from __future__ import annotations

import numpy as np
import pytest

from app.evaluation.matching import match_by_family, rider_pairs, union_boxes

CAR_BOX = [100.0, 100.0, 200.0, 160.0]


def _shifted(box: list[float], dx: float) -> list[float]:
    return [box[0] + dx, box[1], box[2] + dx, box[3]]


@pytest.mark.parametrize(
    ("label_family", "candidate_family", "expect"),
    [("car", "car", 0), ("car", "person", -1), ("person", "person", 0), (None, None, -1)],
)
def test_families_must_agree(
    label_family: str | None, candidate_family: str | None, expect: int
) -> None:
    index, iou = match_by_family([CAR_BOX], (label_family,), [CAR_BOX], (candidate_family,))
    assert index.tolist() == [expect]
    assert iou[0] == (1.0 if expect == 0 else 0.0)


def test_iou_threshold_is_inclusive_at_one_half() -> None:
    # A 100 px wide box shifted by dx overlaps (100 - dx) / (100 + dx): 1/2 at dx = 100/3.
    just = _shifted(CAR_BOX, 100.0 / 3.0 - 1e-6)
    below = _shifted(CAR_BOX, 100.0 / 3.0 + 0.5)
    index, iou = match_by_family([CAR_BOX, CAR_BOX], ("car", "car"), [just, below], ("car", "car"))
    assert index.tolist() == [0, -1]
    assert iou[0] == pytest.approx(0.5, abs=1e-6)


def test_one_to_one_best_iou_first() -> None:
    # Two labels side by side, one detection overlapping both: it goes to the closer label.
    left, right = CAR_BOX, _shifted(CAR_BOX, 60.0)
    det = _shifted(CAR_BOX, 40.0)
    index, _ = match_by_family([left, right], ("car", "car"), [det], ("car",))
    assert index.tolist() == [-1, 0]


@pytest.mark.parametrize(("n_labels", "n_candidates"), [(0, 0), (0, 2), (2, 0)])
def test_empty_inputs(n_labels: int, n_candidates: int) -> None:
    index, iou = match_by_family(
        np.tile(CAR_BOX, (n_labels, 1)), ("car",) * n_labels,
        np.tile(CAR_BOX, (n_candidates, 1)), ("car",) * n_candidates,
    )
    assert index.shape == iou.shape == (n_labels,)
    assert (index == -1).all()


def test_family_count_must_match_boxes() -> None:
    with pytest.raises(ValueError, match="one entry per box"):
        match_by_family([CAR_BOX], (), [CAR_BOX], ("car",))


def test_rider_pairs_person_on_bicycle_not_beside_it() -> None:
    bicycle = [400.0, 150.0, 460.0, 200.0]
    rider = [410.0, 100.0, 450.0, 180.0]  # legs inside the frame, centre over it
    walker = [465.0, 110.0, 490.0, 200.0]  # right next to it, no overlap
    person_idx, bicycle_idx = rider_pairs([walker, rider], [bicycle])
    assert person_idx.tolist() == [1]
    assert bicycle_idx.tolist() == [0]
    np.testing.assert_allclose(
        union_boxes([rider], [bicycle]), [[400.0, 100.0, 460.0, 200.0]]
    )


def test_rider_pairs_empty() -> None:
    person_idx, bicycle_idx = rider_pairs(np.zeros((0, 4)), [[0.0, 0.0, 1.0, 1.0]])
    assert person_idx.size == bicycle_idx.size == 0

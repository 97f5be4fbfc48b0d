"""Error details: one line per problem, the offending value shown short and masked."""

from __future__ import annotations

from typing import Any

import pytest

from app.camera.profile import MAX_ROI_VERTICES, CameraProfile
from app.core.errors import validation_detail


def test_a_huge_value_is_shown_from_its_first_items_and_still_masked() -> None:
    secret = "rtsp://admin:hunter2@cam.local/stream"
    value = [secret, *([[1.0, 2.0]] * 50_000)]
    detail = validation_detail([{"loc": ("roi",), "msg": "too long", "input": value}])
    assert detail.startswith("roi: too long (got ")
    assert "hunter2" not in detail
    assert len(detail) < 120


def test_a_roi_far_over_its_cap_is_refused_by_its_count_naming_the_cap() -> None:
    """Counted before its vertices are read one by one: the message gives the count."""
    ring = [[float(i % 640), float(i // 640)] for i in range(20 * MAX_ROI_VERTICES)]
    base: dict[str, Any] = {
        "image_size": [1280, 720],
        "intrinsics": {"K": [[1000, 0, 640], [0, 1000, 360], [0, 0, 1]]},
        "ground": {"mount": {"height_m": 1.5, "pitch_deg": 5}},
    }
    with pytest.raises(ValueError) as caught:
        CameraProfile.model_validate({**base, "roi": ring})
    message = validation_detail(caught.value)  # type: ignore[arg-type]
    assert f"at most {MAX_ROI_VERTICES} items, not {len(ring)}" in message
    assert message.startswith("roi: ")

"""The README's calibration example runs as written on the shipped demo camera."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import pytest
from test_readme import (  # noqa: F401 - workdir: the shared fixture
    assert_writes_only_under_out,
    blocks,
    run_block,
    workdir,
)

from app.camera.store import load_profile


def test_calibrate_examples(workdir: Path) -> None:  # noqa: F811
    (block,) = blocks("calibrate")
    out = run_block(block, workdir)
    mount = load_profile(workdir / "out" / "demo-fitted.json").ground.mount
    assert mount is not None
    # The demo camera: 1.5 m up, 4° down, level; the README quotes the fit.
    assert mount.height_m == pytest.approx(1.5, rel=0.01)
    assert mount.pitch_deg == pytest.approx(4.0, abs=0.2)
    assert "inliers       21/24" in out and "verdict       well determined" in out
    for png in ("walk-check.png", "check.png"):
        drawn = cv2.imread(str(workdir / "out" / png))
        assert drawn is not None and drawn.shape == (720, 1280, 3)
    clicked = json.loads(out.strip().splitlines()[-1])
    assert clicked["height_m"] == pytest.approx(1.75, abs=0.01)
    assert_writes_only_under_out(workdir)

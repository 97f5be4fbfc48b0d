"""The KITTI tracking development sequence 0001 played as a video source: /events delivers
settled heights for the cars. The video is made here, in a temporary folder, from the
shared frames (skipped when ../shared/data/kitti is absent)."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from fastapi import FastAPI
from support import KITTI, REPO, live_server
from videos import kitti_frames, write_video
from websockets.sync.client import connect

pytestmark = [
    pytest.mark.kitti,
    pytest.mark.skipif(not (KITTI / "tracking" / "image_02" / "0001").is_dir(),
                       reason=f"no KITTI tracking data at {KITTI}"),
]


@pytest.mark.slow
def test_settled_car_heights_from_the_tracking_sequence_as_a_video(
    calibrations: Path, app_for: Callable[..., FastAPI]
) -> None:
    # Played at 2 fps (15.5 s) rather than KITTI's 10, so that a loaded CI machine measures
    # nearly every frame: a source plays in real time and skips what it cannot measure.
    (calibrations / "media").mkdir()  # a source folder: file sources are read only there
    video = write_video(calibrations / "media" / "kitti-0001.mp4", kitti_frames("0001"), 2)
    profile = json.loads((REPO / "calibrations" / "kitti.json").read_text())
    profile["source"] = {"url": str(video)}
    (calibrations / "kitti.json").write_text(json.dumps(profile))
    events: list[dict[str, Any]] = []
    with live_server(app_for()) as url, connect(
        url.replace("http://", "ws://") + "/events?camera=kitti", open_timeout=10
    ) as ws:
        deadline = time.monotonic() + 120
        # The file plays once; when it ends its tracks end, and then nothing comes.
        while time.monotonic() < deadline:
            try:
                events.append(json.loads(ws.recv(timeout=5)))
            except TimeoutError:
                if any(e["type"] == "frame" for e in events):
                    break
    frames = [e for e in events if e["type"] == "frame"]
    track = [e for e in events if e["type"] == "track"]
    assert frames and all(e["stream"] == "source" for e in frames)
    started = {e["track_id"] for e in track if e["event"] == "started"}
    ended = {e["track_id"] for e in track if e["event"] == "ended"}
    assert started and started == ended  # every track ended with the file
    cars = [e for e in track if e["event"] == "settled" and e["label"] == "car"]
    assert len(cars) >= 3, f"{len(frames)} frames measured, {len(started)} tracks"
    heights = sorted(car["height_m"] for car in cars)
    # KITTI cars are 1.4-1.7 m tall; with the shipped level 1.65 m mount the cars on the left
    # of 0001 stand on road about 2° off it and read up to ≈ 30 % short (README, Accuracy).
    assert 1.0 < heights[len(heights) // 2] < 1.8
    assert all(0.6 < h < 2.5 for h in heights), heights
    assert all(0 < car["height_sigma_m"] <= max(0.05, 0.03 * car["height_m"]) for car in cars)

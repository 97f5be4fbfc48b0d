"""Implausible objects are in the response but not in counts, /latest counts or /metrics."""

from __future__ import annotations

import re

from fastapi.testclient import TestClient
from scenes import encode, render_people, scene_profile

CONES = [(d, 0.3, x) for d in (5.0, 7.0, 9.0) for x in (-3.0, -1.5, 1.5, 3.0)]


def _people_measured(metrics: str) -> float:
    match = re.search(r'mohe_objects_measured_total\{camera="scene",label="person"\} (\S+)',
                      metrics)
    return float(match.group(1)) if match else 0.0


def test_only_the_walker_is_counted(client: TestClient) -> None:
    jpeg = encode(render_people(scene_profile(), [(8.0, 1.75, 0.0), *CONES]))
    before = _people_measured(client.get("/metrics").text)
    body = client.post("/estimate?camera=scene", content=jpeg,
                       headers={"Content-Type": "image/jpeg"}).json()
    flagged = [o for o in body["objects"] if o["reason"] == "implausible_height"]
    assert len(flagged) >= 6
    # The 0.3 m cones (and, in guided mode, a cone's top found alone by the whole-frame
    # pass just below the band: 0.07 m) are all far under the person range.
    assert all(o["height_m"] is None and 0.0 < o["height_raw_m"] < 0.5 for o in flagged)
    assert body["counts"] == {"person": 1}
    assert client.get("/cameras/scene/latest").json()["counts"] == {"person": 1}
    assert _people_measured(client.get("/metrics").text) - before == 1.0

    everything = client.post("/estimate?camera=scene&include_implausible=true", content=jpeg,
                             headers={"Content-Type": "image/jpeg"}).json()
    assert everything["counts"]["person"] >= 7
    assert all(o["reason"] is None for o in everything["objects"])

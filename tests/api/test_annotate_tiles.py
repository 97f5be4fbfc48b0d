"""annotate=tiles: the annotated frame shows the detector inputs that ran."""

from __future__ import annotations

import json

import cv2
import numpy as np
from fastapi.testclient import TestClient
from scenes import encode, render_person, scene_profile


def _post(client: TestClient, annotate: str, mode: str) -> tuple[np.ndarray, dict[str, object]]:
    frame = render_person(scene_profile(), distance_m=20.0, height_m=1.75)
    r = client.post("/estimate", content=encode(frame), headers={"Content-Type": "image/jpeg"},
                    params={"annotate": annotate, "input_mode": mode})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "image/jpeg"
    image = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    return image, json.loads(r.headers["X-Mohe-Result"])


def _magenta(image: np.ndarray) -> np.ndarray:
    b, g, r = (image[..., k].astype(int) for k in range(3))
    return (b > 200) & (r > 200) & (g < 80)


def test_tiles_are_drawn_only_when_asked(client: TestClient) -> None:
    plain, body = _post(client, "1", "guided")
    tiled, tiled_body = _post(client, "tiles", "guided")
    assert body["objects"] == tiled_body["objects"]
    assert _magenta(plain).sum() < 50
    mask = _magenta(tiled)
    # The band of the scene camera (horizon at row 290): one input from about 100 px above
    # the horizon (the tops of far objects) down to 440 px, where a 1 m object reaches the
    # reliable size, grown by that size (98 px) for objects reaching into it from below.
    assert mask.sum() > 2000
    ys = np.flatnonzero(mask.any(axis=1))
    assert ys.min() < 40  # the caption in the top-left corner
    band = ys[ys > 40]
    assert 150 < band.min() < 250 and 500 < band.max() < 580


def test_annotate_rejects_other_words(client: TestClient) -> None:
    frame = render_person(scene_profile(), distance_m=20.0, height_m=1.75)
    r = client.post("/estimate", content=encode(frame), headers={"Content-Type": "image/jpeg"},
                    params={"annotate": "boxes"})
    assert r.status_code == 422 and "annotate" in r.text

"""The web UI's server side: pages and assets shipped in the package (no CDN), their
security headers, /web-config, and the newest frame as JPEG (raw, annotated, resized)."""

from __future__ import annotations

import re
from collections.abc import Callable

import cv2
import numpy as np
from fastapi import FastAPI
from fastapi.testclient import TestClient
from scenes import encode, render_person, scene_profile
from support import serving

from app.api.routes.web import STATIC

PAGES = ("index.html", "camera.html", "calibrate.html")


def _decode(data: bytes) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None
    return image


def test_the_fleet_page_is_served_at_the_root_with_a_strict_policy(client: TestClient) -> None:
    response = client.get("/")
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("text/html")
    assert 'id="cards"' in response.text
    policy = response.headers["content-security-policy"]
    assert "default-src 'self'" in policy and "connect-src 'self'" in policy
    assert client.get("/ui/fleet.js").headers["content-security-policy"] == policy


def test_every_asset_the_pages_name_is_shipped_and_none_is_remote(client: TestClient) -> None:
    named: set[str] = set()
    for page in PAGES:
        named |= set(re.findall(r'(?:src|href)="(/ui/[^"]+)"', (STATIC / page).read_text()))
        assert client.get(f"/ui/{page}").status_code == 200
    assert {"/ui/mohe.js", "/ui/style.css", "/ui/fleet.js", "/ui/camera.js"} <= named
    for url in named:
        assert client.get(url).status_code == 200, url
    for path in STATIC.iterdir():
        text = path.read_text().replace('xmlns="http://www.w3.org/2000/svg"', "")  # a name only
        assert not re.search(r"https?://", text), f"{path.name} names a remote URL"


def test_web_config_says_whether_to_ask_for_the_key(app_for: Callable[..., FastAPI]) -> None:
    with serving(app_for()) as open_client:
        assert open_client.get("/web-config").json()["auth"] is False
    with serving(app_for(api_key="web-config-key-0123456789")) as keyed:
        assert keyed.get("/web-config").json()["auth"] is True  # public: asked before the key
        assert keyed.get("/").status_code == 200
        assert keyed.get("/cameras/scene/frame.jpg").status_code == 401
        assert keyed.post("/ws-ticket").status_code == 401


def test_the_newest_frame_comes_back_raw_annotated_and_resized(client: TestClient) -> None:
    missing = client.get("/cameras/scene/frame.jpg")
    assert missing.status_code == 404 and missing.json()["error"] == "no_frame_yet"
    assert client.get("/cameras/nope/frame.jpg").json()["error"] == "unknown_camera"
    frame = render_person(scene_profile(), distance_m=7.0, height_m=1.75)
    body = client.post("/estimate", content=encode(frame),
                       headers={"Content-Type": "image/jpeg"}).json()
    x1, y1, _, y2 = (round(v) for v in body["objects"][0]["box"])

    raw = client.get("/cameras/scene/frame.jpg", params={"annotated": False})
    assert raw.headers["content-type"] == "image/jpeg" and raw.headers["x-mohe-frame"] == "1"
    raw_px = _decode(raw.content)
    assert raw_px.shape == frame.shape
    assert np.abs(raw_px.astype(int) - frame).mean() < 3  # the frame itself, JPEG-compressed

    drawn = _decode(client.get("/cameras/scene/frame.jpg").content)
    left_edge = (slice(y1 - 2, y2 + 2), slice(x1 - 2, x1 + 3))
    edge = np.abs(drawn[left_edge].astype(int) - raw_px[left_edge])
    assert edge.mean() > 20  # the box's left edge is drawn

    small = _decode(client.get("/cameras/scene/frame.jpg", params={"width": 320}).content)
    assert small.shape == (180, 320, 3)
    assert client.get("/cameras/scene/frame.jpg", params={"width": -1}).status_code == 422

    client.post("/estimate", content=encode(frame), headers={"Content-Type": "image/jpeg"})
    assert client.get("/cameras/scene/frame.jpg").headers["x-mohe-frame"] == "2"

"""The web UI in a real headless Chromium against a real uvicorn on 127.0.0.1.

What a person would see: a card per shipped camera with no console error and no request to
another host; heights of a frame posted to /estimate appear on the fleet page within
seconds; an ROI clicked on the calibration page lands in the profile file; the camera
page's live view follows a /stream client; a dropped file is measured over /stream; markers
clicked and typed in are fitted, and a poor set is refused.
"""

from __future__ import annotations

import re
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from browsing import KEY, Watched
from scenes import encode, render_person, scene_profile
from support import KITTI, REPO

from app.calibration.ground_grid import ground_to_image
from app.camera.store import load_profile
from app.client import MoheClient
from app.geometry.fitting import fit_markers

SHIPPED = tuple(sorted(p.stem for p in (REPO / "calibrations").glob("*.json")))


def _post(server: str, camera: str, frame: bytes) -> dict[str, Any]:
    response = httpx.post(
        f"{server}/estimate", params={"camera": camera}, content=frame,
        headers={"X-API-Key": KEY, "Content-Type": "image/jpeg"}, timeout=60,
    )
    assert response.status_code == 200, response.text
    body: dict[str, Any] = response.json()
    return body


def _height_texts(body: dict[str, Any]) -> list[str]:
    """How the pages print each measured height: '1.74 ± 0.02 m'."""
    return [f"{o['height_m']:.2f} ± {o['height_sigma_m']:.2f} m"
            for o in body["objects"] if o["height_m"] is not None]


def _wait(predicate: Any, timeout_s: float = 8.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.1)


@pytest.fixture(scope="module")
def person_frame() -> bytes:
    """The scene camera's frame of a 1.75 m person 7 m ahead."""
    data: bytes = encode(render_person(scene_profile(), distance_m=7.0, height_m=1.75))
    return data


def test_fleet_page_asks_for_the_key_once_and_shows_every_camera(
    watched: Watched, server: str
) -> None:
    page = watched.page
    page.goto("/")
    page.locator("#key-dialog input").fill(KEY)
    page.locator("#key-dialog button").click()
    served = httpx.get(f"{server}/cameras", headers={"X-API-Key": KEY}).json()["cameras"]
    failing = {c["id"] for c in served if c["source"] and c["source"]["state"] == "error"}
    for camera in (*SHIPPED, "scene"):
        card = page.locator(f'.card[data-camera="{camera}"]')
        card.wait_for()
        # A shipped source that cannot open here (demo-walk before `make run` made its
        # video) says so; every other camera is ready.
        expected = "source error" if camera in failing else "ready"
        page.wait_for_function(
            "([sel, text]) => document.querySelector(sel).innerText.includes(text)",
            arg=[f'.card[data-camera="{camera}"] .status', expected], timeout=5000,
        )
    assert watched.wait_polls("/cameras") == [200, 200]  # polls go on, every one authorised
    assert page.evaluate("sessionStorage.getItem('mohe.apiKey')") == KEY
    page.reload()
    page.locator('.card[data-camera="scene"]').wait_for()
    assert page.locator("#key-dialog").count() == 0  # kept for the session, not asked again
    assert watched.errors == []
    assert watched.foreign_requests() == []
    assert not any(KEY in url for url in watched.requests + watched.sockets)


def test_heights_posted_to_estimate_appear_on_the_fleet_page(
    keyed: Watched, server: str, person_frame: bytes
) -> None:
    page = keyed.page
    page.goto("/")
    card = page.locator('.card[data-camera="scene"]')
    card.wait_for()
    _post(server, "demo", (REPO / "examples" / "frame.jpg").read_bytes())
    if KITTI.is_dir() and (KITTI / "object" / "image_2" / "000001.png").is_file():
        _post(server, "kitti", (KITTI / "object" / "image_2" / "000001.png").read_bytes())
    body = _post(server, "scene", person_frame)
    expected = _height_texts(body)
    assert expected and abs(body["objects"][0]["height_m"] - 1.75) < 0.1
    started = time.monotonic()
    page.wait_for_function(
        "([sel, text]) => document.querySelector(sel)?.innerText.includes(text)",
        arg=['.card[data-camera="scene"] .objects', expected[0]], timeout=5000,
    )
    assert time.monotonic() - started < 5.0
    thumb = card.locator("img.thumb")
    thumb.wait_for()
    page.wait_for_function(
        "sel => document.querySelector(sel)?.naturalWidth === 480",
        arg='.card[data-camera="scene"] img.thumb',
    )
    assert card.locator(".frames").inner_text() != "0"
    page.wait_for_timeout(800)
    keyed.screenshot("fleet")
    assert keyed.errors == []


def _canvas_click(
    page: Any, selector: str, fractions: list[tuple[float, float]]
) -> list[list[float]]:
    """Click at fractions of a canvas; returns the image pixels the page will have used."""
    size = page.evaluate(f"[document.querySelector('{selector}').width, "
                         f"document.querySelector('{selector}').height]")
    pixels = []
    for fx, fy in fractions:
        box = page.locator(selector).bounding_box()  # each time: a click may change the layout
        x, y = fx * box["width"], fy * box["height"]
        page.locator(selector).click(position={"x": x, "y": y})
        pixels.append([x / box["width"] * size[0], y / box["height"] * size[1]])
    return pixels


def test_an_roi_clicked_on_the_calibration_page_is_saved_in_the_profile(
    keyed: Watched, server: str, calibrations: Path
) -> None:
    camera = "mohe-paper-00"  # a strong lens model: the clicks must be undistorted
    page = keyed.page
    page.goto(f"/ui/calibrate.html?id={camera}")
    page.wait_for_function("() => document.querySelector('#summary tbody').children.length > 0")
    page.locator("#mode-roi").click()
    clicked = _canvas_click(page, "#view", [(0.05, 0.95), (0.2, 0.55), (0.8, 0.55), (0.95, 0.95)])
    assert page.locator("#roi-count").inner_text() == "4"
    page.locator("#roi-save").click()
    page.get_by_text("ROI saved (4 corners)").wait_for()

    saved = load_profile(calibrations / f"{camera}.json")
    assert saved.roi is not None and len(saved.roi) == 4
    expected = saved.geometry().undistort(np.array(clicked))
    # Mouse events land on whole CSS pixels, about 1.5 image pixels here.
    assert np.abs(np.array(saved.roi) - expected).max() < 2.0
    assert np.abs(np.array(saved.roi) - np.array(clicked)).max() > 5  # undistortion did act
    # The running camera uses it at once: the summary and the geometry route agree.
    assert "4 corners" in page.locator("#summary").inner_text()
    served = httpx.get(f"{server}/cameras/{camera}/geometry", headers={"X-API-Key": KEY}).json()
    assert served["roi"] == [list(p) for p in saved.roi]
    assert keyed.errors == []


@pytest.mark.slow
def test_camera_page_live_view_follows_a_stream_client(
    keyed: Watched, server: str
) -> None:
    page = keyed.page
    page.goto("/ui/camera.html?id=scene")
    page.locator("#status").wait_for()
    page.wait_for_timeout(1000)
    before = int(page.locator("#live").get_attribute("data-frames") or 0)
    profile = scene_profile()
    with MoheClient(server, api_key=KEY) as client, client.stream(camera="scene") as stream:
        for i in range(12):  # a 1.75 m person walking towards the camera: one track
            frame = render_person(profile, distance_m=9.0 - 0.25 * i, height_m=1.75,
                                  lateral_m=0.5)
            stream.send(encode(frame))
            got = stream.recv(timeout=60)
            assert got.error is None and got.frame is not None
            last = got.frame.model_dump()
            time.sleep(0.15)
    page.wait_for_function(
        "n => Number(document.querySelector('#live').dataset.frames) >= n", arg=before + 12,
        timeout=5000,
    )
    texts = _height_texts(last)
    page.wait_for_function(
        "t => document.querySelector('#objects').innerText.includes(t)", arg=texts[0]
    )
    assert page.locator("#histograms canvas[data-class='person']").count() == 1
    page.wait_for_timeout(800)
    keyed.screenshot("camera")
    assert keyed.errors == []


def test_a_dropped_image_is_measured_over_the_stream(
    keyed: Watched, server: str, person_frame: bytes, tmp_path: Path
) -> None:
    path = tmp_path / "person.jpg"
    path.write_bytes(person_frame)
    page = keyed.page
    page.goto("/ui/camera.html?id=scene")
    page.locator("#status").wait_for()
    with page.expect_websocket() as opened:
        page.locator("#file").set_input_files(str(path))
    page.locator("#dropped-view").wait_for(state="visible")
    assert page.locator("#message").inner_text() == ""
    page.get_by_text("person.jpg", exact=True).wait_for()
    assert opened.value.url.split("?")[0].endswith("/stream")
    # The table lists every object, unmeasured ones with their reason: the walker's row is
    # the one with a height.
    rows = page.locator("#objects tbody tr").all_inner_texts()
    heights = [float(m.group(1)) for r in rows if (m := re.search(r"(\d+\.\d+) ±", r))]
    assert heights, rows
    assert abs(heights[0] - 1.75) < 0.1
    # It went over /stream with a ticket: the key is in no URL.
    assert not any(KEY in u for u in keyed.requests + keyed.sockets)
    assert keyed.errors == []


def test_markers_are_fitted_and_a_poor_set_refused(keyed: Watched, server: str) -> None:
    page = keyed.page
    _post(server, "scene", encode(render_person(scene_profile(), distance_m=7.0, height_m=1.75)))
    page.goto("/ui/calibrate.html?id=scene")
    page.wait_for_function("() => document.querySelector('#summary tbody').children.length > 0")
    page.locator("#mode-markers").click()
    geometry = scene_profile().geometry()
    ground = np.array([[-2.0, 4.0], [2.0, 4.0], [-3.0, 9.0], [3.0, 9.0], [0.0, 6.0], [1.0, 12.0]])
    pixels, ok = ground_to_image(geometry, ground)
    assert ok.all()
    size = geometry.image_size

    def add(count: int) -> None:
        fractions = [(u / size[0], v / size[1]) for u, v in pixels[:count]]
        _canvas_click(page, "#view", fractions)
        rows = page.locator("#markers tbody tr")
        for i in range(count):
            rows.nth(i).locator("input[data-key=x]").fill(str(ground[i, 0]))
            rows.nth(i).locator("input[data-key=z]").fill(str(ground[i, 1]))

    add(3)
    page.locator("#markers-fit").click()
    page.get_by_text(re.compile("Refused: markers")).wait_for()
    assert page.locator("#markers-save").is_disabled()

    for _ in range(3):
        page.locator("#markers tbody tr button").first.click()
    add(len(ground))
    page.locator("#markers-fit").click()
    report = page.locator("#fit-report")
    page.get_by_text(re.compile("m above the ground")).wait_for()
    fitted = float(re.search(r"Camera (\d+\.\d+) m", report.inner_text()).group(1))  # type: ignore[union-attr]
    # The page reports the fit of the pixels it was clicked at (whole CSS pixels, so not
    # exactly the true ones): the same fit here, and near the true 1.5 m camera height.
    cells = page.locator("#markers tbody tr").evaluate_all(
        "rows => rows.map(r => [r.children[1].innerText, r.children[2].innerText])"
    )
    used = np.array(cells, dtype=float)
    here = fit_markers(used, ground, geometry.K, geometry.distortion_model, geometry.distortion)
    assert abs(fitted - here.pose.ground.height_m) < 0.002
    assert abs(fitted - 1.5) < 0.03
    assert page.locator("#markers-save").is_enabled()
    page.wait_for_timeout(300)
    keyed.screenshot("calibration")
    # The one error logged is the browser noting the refused fit's 422.
    assert len(keyed.errors) == 1 and "422" in keyed.errors[0], keyed.errors


def test_a_dropped_video_is_measured_frame_by_frame(
    keyed: Watched, server: str, tmp_path: Path
) -> None:
    import cv2

    path = tmp_path / "walk.webm"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"VP80"), 10, (1280, 720))
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write VP8 WebM")
    for i in range(15):  # 1.5 s of a 1.75 m person walking towards the camera
        writer.write(render_person(scene_profile(), distance_m=9.0 - 0.2 * i, height_m=1.75))
    writer.release()
    before = httpx.get(f"{server}/cameras/scene", headers={"X-API-Key": KEY}).json()
    page = keyed.page
    page.goto("/ui/camera.html?id=scene")
    page.locator("#status").wait_for()
    page.locator("#file").set_input_files(str(path))
    page.get_by_text(re.compile(r"walk\.webm: frame 8 at 1\.4 s")).wait_for(timeout=60_000)
    after = httpx.get(f"{server}/cameras/scene", headers={"X-API-Key": KEY}).json()
    assert after["frames_processed"] - before["frames_processed"] == 8  # 0, 0.2 … 1.4 s
    # The table lists every object, unmeasured ones with their reason: the walker's row is
    # the one with a height.
    rows = page.locator("#objects tbody tr").all_inner_texts()
    heights = [float(m.group(1)) for r in rows if (m := re.search(r"(\d+\.\d+) ±", r))]
    assert heights, rows
    assert abs(heights[0] - 1.75) < 0.1
    assert keyed.errors == []

"""What the web pages tell an operator when something is wrong, in a real headless Chromium
against a real uvicorn on 127.0.0.1.

A broken profile, a video file that is not there and an RTSP server that refuses the
connection each say why on the fleet card and on the camera page, with the retry countdown;
a camera with no frame yet says so instead of showing a broken image; a dropped file that is
no image is refused with its reason and the live view comes back; a wrong API key is called
a wrong key; the reason an object has no height is written in words; the calibration
page's distance labels keep their spacing on screen.
"""

from __future__ import annotations

import json
import re
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
from browsing import KEY, Watched
from scenes import encode, render_people, render_person, scene_profile
from support import free_port

from app.camera.store import save_profile
from app.geometry.henet import REASONS as GEOMETRY_REASONS
from app.pipeline.plausibility import IMPLAUSIBLE_HEIGHT
from app.pipeline.plausibility import REASONS as PLAUSIBILITY_REASONS

#: Every code the API can give as an object's ``reason``.
REASON_CODES = {*GEOMETRY_REASONS, *PLAUSIBILITY_REASONS}
#: The calibration page keeps its distance labels at least this far apart (CSS px).
LABEL_GAP_PX = 18.0


@pytest.fixture(scope="module")
def calibrations(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The scene camera, a nearly level one, a profile that does not validate, one whose video
    file is missing and one whose RTSP server refuses connections."""
    folder = tmp_path_factory.mktemp("calibrations")
    save_profile(scene_profile(), folder / "scene.json")
    level = scene_profile(pitch_deg=0.5).model_copy(update={"id": "level"})
    save_profile(level, folder / "level.json")  # ground out to the horizon: crowded lines
    (folder / "broken.json").write_text(json.dumps({"image_size": [1280, 720]}))
    base = scene_profile().model_dump(mode="json", exclude_none=True)
    missing = folder / "media" / "gone.mp4"  # an allowed source folder, the file gone
    sources = {"lost-file": {"url": str(missing), "fps": 2.0},
               "refused": {"url": f"rtsp://127.0.0.1:{free_port()}/live", "fps": 2.0}}
    for name, source in sources.items():
        profile = {**base, "id": name, "source": source}
        (folder / f"{name}.json").write_text(json.dumps(profile))
    return folder


def _cameras(server: str) -> dict[str, dict[str, Any]]:
    body = httpx.get(f"{server}/cameras", headers={"X-API-Key": KEY}).json()
    return {c["id"]: c for c in body["cameras"]}


def _wait_source_error(server: str, camera: str) -> dict[str, Any]:
    """The camera's source status once it has failed to open at least once."""
    for _ in range(200):
        source: dict[str, Any] = _cameras(server)[camera]["source"]
        if source["state"] == "error" and source["reason"]:
            return source
        time.sleep(0.1)
    raise AssertionError(f"the source of {camera} never failed: {source}")


def _post(server: str, camera: str, frame: bytes) -> dict[str, Any]:
    response = httpx.post(
        f"{server}/estimate", params={"camera": camera}, content=frame,
        headers={"X-API-Key": KEY, "Content-Type": "image/jpeg"}, timeout=60,
    )
    assert response.status_code == 200, response.text
    body: dict[str, Any] = response.json()
    return body


def test_the_api_gives_a_source_failure_and_its_retry_countdown(server: str) -> None:
    source = _wait_source_error(server, "lost-file")
    assert source["reason"] == "cannot open the source"  # whatever the cause, no path
    assert source["retry_at"] is not None
    assert 0.0 <= source["next_retry_in_s"] <= 30.0


def test_fleet_cards_say_why_a_camera_is_broken(keyed: Watched, server: str) -> None:
    for camera in ("lost-file", "refused"):
        _wait_source_error(server, camera)
    served = _cameras(server)
    page = keyed.page
    page.goto("/")
    problems = {}
    for camera in ("broken", "lost-file", "refused"):
        card = page.locator(f'.card[data-camera="{camera}"]')
        card.wait_for()
        problem = card.locator(".problem")
        problem.wait_for()  # visible words on the card, not a tooltip
        problems[camera] = problem.inner_text()
    assert served["broken"]["error"] and served["broken"]["error"] in problems["broken"]
    for camera in ("lost-file", "refused"):
        reason = served[camera]["source"]["reason"]
        assert reason in problems[camera], (camera, problems[camera])
        assert re.search(r"retry in \d+ s|retrying now", problems[camera]), problems[camera]
        badge = page.locator(f'.card[data-camera="{camera}"] .status')
        assert "idle" not in badge.inner_text()
        assert "error" in (badge.get_attribute("class") or "")
    assert "cannot open the source" in problems["lost-file"]
    # The countdown moves between polls.
    first = problems["lost-file"]
    page.wait_for_function(
        "([sel, old]) => document.querySelector(sel).innerText !== old",
        arg=['.card[data-camera="lost-file"] .problem', first], timeout=8000,
    )
    # A camera with nothing wrong shows no problem line.
    page.locator('.card[data-camera="scene"]').wait_for()
    assert page.locator('.card[data-camera="scene"] .problem').is_hidden()
    keyed.screenshot("fleet-faults", docs=False)
    assert keyed.errors == []


def test_camera_page_names_its_source_and_why_it_fails(keyed: Watched, server: str) -> None:
    source = _wait_source_error(server, "refused")
    page = keyed.page
    page.goto("/ui/camera.html?id=refused")
    line = page.locator("#source")
    page.wait_for_function(
        "text => document.querySelector('#source').innerText.includes(text)",
        arg=source["reason"],
    )
    text = line.inner_text()
    assert source["url"] in text and "error" in text
    assert re.search(r"retry in \d+ s|retrying now", text), text
    # The page's status says the camera does not work, not just "ready".
    assert "source error" in page.locator("#status").inner_text()
    keyed.screenshot("camera-source-error", docs=False)

    page.goto("/ui/camera.html?id=broken")
    error = _cameras(server)["broken"]["error"]
    page.get_by_text(error).first.wait_for()
    assert "profile does not load" in page.locator("#source").inner_text()
    keyed.screenshot("camera-profile-error", docs=False)
    page.goto("/ui/camera.html?id=scene")
    page.wait_for_function(
        "() => document.querySelector('#source').innerText.includes('no pulled source')"
    )
    assert keyed.errors == []


def test_camera_page_says_no_frame_yet(keyed: Watched, server: str) -> None:
    page = keyed.page
    page.goto("/ui/camera.html?id=lost-file")
    page.locator("#status").wait_for()
    assert keyed.wait_polls("/cameras/lost-file") == [200, 200]  # a couple of polls
    empty = page.locator("#live-empty")
    assert empty.is_visible() and "no frame yet" in empty.inner_text()
    # No <img> without a picture (the broken-image icon) is on view.
    broken = page.evaluate(
        "() => [...document.querySelectorAll('img')].filter(i => i.offsetParent !== null"
        " && !(i.complete && i.naturalWidth > 0)).length"
    )
    assert broken == 0
    keyed.screenshot("camera-no-frame", docs=False)
    assert keyed.errors == []


def test_a_dropped_non_image_is_refused_and_the_live_view_returns(
    keyed: Watched, server: str, tmp_path: Path
) -> None:
    _post(server, "scene", encode(render_person(scene_profile(), distance_m=7.0, height_m=1.75)))
    notes = tmp_path / "notes.txt"
    notes.write_text("shopping: milk, eggs\n")
    page = keyed.page
    page.goto("/ui/camera.html?id=scene")
    page.wait_for_function("() => Number(document.querySelector('#live').dataset.frames) > 0")
    page.locator("#file").set_input_files(str(notes))
    message = page.locator("#message")
    page.wait_for_function(
        "() => document.querySelector('#message').innerText.includes('notes.txt')"
    )
    assert "measuring" not in page.locator("#live-info").inner_text()
    assert page.locator("#live").is_visible()
    assert page.locator("#dropped-view").is_hidden()
    page.wait_for_function(
        "() => /^frame \\d+$/.test(document.querySelector('#live-info').innerText)"
    )
    keyed.screenshot("camera-dropped-text", docs=False)
    assert "notes.txt" in message.inner_text()
    # The error was shown, not thrown.
    assert [e for e in keyed.errors if "uncaught" in e] == []


def test_a_wrong_api_key_is_called_a_wrong_key(watched: Watched, server: str) -> None:
    page = watched.page
    page.goto("/")
    for attempt in range(4):  # however often it is typed wrong
        page.locator("#key-dialog input").fill(f"not-the-key-{attempt}")
        page.locator("#key-dialog button").click()
        page.locator("#key-dialog").get_by_text(re.compile("wrong key", re.I)).wait_for()
    watched.screenshot("wrong-key", docs=False)
    page.locator("#key-dialog input").fill(KEY)
    page.locator("#key-dialog button").click()
    page.locator('.card[data-camera="scene"]').wait_for()
    assert watched.wait_polls("/cameras", 1) == [200]  # the next poll is let in too
    assert page.locator("#key-dialog").count() == 0


def test_reasons_are_shown_in_words(keyed: Watched, server: str) -> None:
    page = keyed.page
    page.goto("/")
    words = page.evaluate("Mohe.REASON_WORDS")
    assert set(words) == REASON_CODES
    assert all(" " in w or "_" not in w for w in words.values())
    # A 1.75 m walker and a 2.9 m "person" (no person is that tall).
    frame = render_people(scene_profile(), [(7.0, 1.75, -1.0), (8.0, 2.9, 1.5)])
    body = _post(server, "scene", encode(frame))
    shown = {o["reason"] for o in body["objects"] if o["reason"] and o["in_roi"]}
    assert IMPLAUSIBLE_HEIGHT in shown, body["objects"]
    card = page.locator('.card[data-camera="scene"] .objects')
    for code in shown:
        page.wait_for_function(
            "([sel, text]) => document.querySelector(sel)?.innerText.includes(text)",
            arg=['.card[data-camera="scene"] .objects', words[code]],
        )
    text = card.inner_text()
    assert not any(code in text for code in REASON_CODES), text
    page.goto("/ui/camera.html?id=scene")
    page.locator("#objects button.fold").click()  # the objects without a height, unfolded
    page.wait_for_function(
        "t => document.querySelector('#objects').innerText.includes(t)",
        arg=words[IMPLAUSIBLE_HEIGHT],
    )
    table = page.locator("#objects").inner_text()
    assert not any(code in table for code in REASON_CODES), table
    assert keyed.errors == []


def test_distance_labels_keep_their_spacing(keyed: Watched, server: str) -> None:
    page = keyed.page
    page.add_init_script("""
      window.labelsDrawn = [];
      const fill = CanvasRenderingContext2D.prototype.fillText;
      CanvasRenderingContext2D.prototype.fillText = function (text, x, y) {
        if (this.canvas.id === 'view' && /^z \\d/.test(text)) {
          const scale = this.canvas.clientWidth / this.canvas.width;
          const width = this.measureText(text).width;
          window.labelsDrawn.push([text, x * scale, (x + width) * scale, y * scale]);
        }
        return fill.apply(this, arguments);
      };
    """)
    page.goto("/ui/calibrate.html?id=level")
    page.wait_for_function("() => document.querySelector('#summary tbody').children.length > 0")
    page.wait_for_timeout(500)
    labels = page.evaluate("() => { window.labelsDrawn = []; draw(); return window.labelsDrawn; }")
    assert len(labels) >= 2, labels
    # Each pair: baselines LABEL_GAP_PX apart, or that much room between them side by side.
    for i, (_, left1, right1, base1) in enumerate(labels):
        for _, left2, right2, base2 in labels[i + 1:]:
            side_by_side = max(left1, left2) - min(right1, right2)
            assert abs(base1 - base2) >= LABEL_GAP_PX or side_by_side >= LABEL_GAP_PX, labels
    # The nearest line keeps its label.
    distances = [float(label[0].split()[1]) for label in labels]
    geometry = httpx.get(f"{server}/cameras/level/geometry", headers={"X-API-Key": KEY}).json()
    step = geometry["grid_step_m"]
    near = min(line["value_m"] for line in geometry["grid"] if line["axis"] == "z"
               and line["value_m"] % (5 * step) == 0 and line["segments"])
    assert min(distances) == near
    keyed.screenshot("calibration-labels", docs=False)
    assert keyed.errors == []

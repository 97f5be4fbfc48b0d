"""The camera page's object list, in a real headless Chromium against a real uvicorn: an
operator sees heights first, the objects without one folded under a count of why."""

from __future__ import annotations

from typing import Any

import httpx
from browsing import KEY, Watched
from scenes import encode, render_people, scene_profile


def _post(server: str, frame: bytes) -> dict[str, Any]:
    response = httpx.post(
        f"{server}/estimate", params={"camera": "scene"}, content=frame,
        headers={"X-API-Key": KEY, "Content-Type": "image/jpeg"}, timeout=60,
    )
    assert response.status_code == 200, response.text
    body: dict[str, Any] = response.json()
    return body


def _rows(page: Any) -> list[tuple[str, bool]]:
    """(text, visible) of every row of the object table, in order."""
    rows: list[tuple[str, bool]] = page.evaluate(
        "() => [...document.querySelectorAll('#objects tbody tr')]"
        ".map(r => [r.innerText, !r.hidden])")
    return rows


def test_measured_objects_come_first_and_the_rest_fold_under_a_count(
    keyed: Watched, server: str
) -> None:
    # Listed first by the detector: a 2.9 m "person" (implausible); then a 1.75 m walker.
    frame = render_people(scene_profile(), [(8.0, 2.9, 1.5), (7.0, 1.75, -1.0)])
    body = _post(server, encode(frame))
    measured = [o for o in body["objects"] if o["height_m"] is not None]
    rejected = [o for o in body["objects"] if o["height_m"] is None]
    assert measured and rejected, body["objects"]
    page = keyed.page
    page.goto("/ui/camera.html?id=scene")
    page.wait_for_selector("#objects button.fold")
    rows = _rows(page)
    n = len(measured)
    assert all(visible and " m" in text for text, visible in rows[:n]), rows
    fold = page.locator("#objects button.fold")
    text = fold.inner_text()
    assert text.startswith(f"{len(rejected)} not measured: "), text
    assert "implausible" in text and "implausible_height" not in text
    assert [visible for _, visible in rows[n + 1:]] == [False] * len(rejected)
    assert fold.get_attribute("aria-expanded") == "false"
    fold.click()
    assert fold.get_attribute("aria-expanded") == "true"
    page.wait_for_function(
        "() => [...document.querySelectorAll('#objects tr.not-measured')].every(r => !r.hidden)")
    opened = page.locator("#objects").inner_text()
    assert "implausible height for its class" in opened
    assert keyed.errors == []

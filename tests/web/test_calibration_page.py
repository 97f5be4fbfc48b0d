"""The calibration page's self-calibration panel in a real Chromium: a running session's
fit, and the committed one, show the fitted focal length, field of view and lens k1 with
their σ, as the API states them."""

from __future__ import annotations

import math
import shutil
from pathlib import Path
from typing import Any

import httpx
import pytest
from browsing import KEY, Watched
from scenes import encode, render_person, scene_profile
from support import REPO

from app.camera.store import load_profile, save_profile

# The astronaut cut-out is a half-length portrait, wider than a standing person.
SPOTS = [(d, x) for d in (4.0, 6.0, 9.0, 13.0) for x in (-1.5, 0.5, 2.0)]
HEADERS = {"X-API-Key": KEY}


@pytest.fixture(scope="module")
def calibrations(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The shipped profiles and a scene camera with its K measured but its mount guessed."""
    folder = tmp_path_factory.mktemp("calibrations")
    for path in sorted((REPO / "calibrations").glob("*.json")):
        shutil.copy(path, folder / path.name)
    wrong = scene_profile().model_copy(
        update={"ground": {"mount": {"height_m": 2.5, "pitch_deg": 0.0, "roll_deg": 0.0}},
                "detector": {"input_mode": "tiles"}})
    save_profile(wrong, folder / "scene.json")
    return folder


def lens_rows(page: Any) -> dict[str, str]:
    """The fitted-lens table as the user reads it: label -> value."""
    rows = page.locator("#selfcal-lens tr")
    return {rows.nth(i).locator("th").inner_text(): rows.nth(i).locator("td").inner_text()
            for i in range(rows.count())}


def hfov_deg(focal_px: float, width: int) -> float:
    return math.degrees(2.0 * math.atan(0.5 * width / focal_px))


def test_the_fitted_focal_length_field_of_view_and_k1_are_shown_with_their_sigma(
    keyed: Watched, server: str, calibrations: Path
) -> None:
    url = f"{server}/cameras/scene/calibration"
    page = keyed.page
    page.goto("/ui/calibrate.html?id=scene")
    page.locator("#selfcal-height").fill("1.75")
    page.locator("#selfcal-focal").check()
    with page.expect_response(lambda r: r.url.endswith("/calibration")) as started:
        page.locator("#selfcal-start").click()
    assert started.value.status == 201, started.value.text()
    truth = scene_profile(pitch_deg=8.0)
    for d, x in SPOTS:
        jpeg = encode(render_person(truth, distance_m=d, height_m=1.75, lateral_m=x))
        sent = httpx.post(f"{server}/estimate?camera=scene", content=jpeg, timeout=120,
                          headers={**HEADERS, "Content-Type": "image/jpeg"})
        assert sent.status_code == 200, sent.text
    collected = httpx.get(url, headers=HEADERS, timeout=120).json()["observations"]
    # The page's polls, until one has every frame's observations: the page shows its fit.
    for _ in range(10):
        with page.expect_response(lambda r: r.url.endswith("/calibration")
                                  and r.request.method == "GET", timeout=60_000) as polled:
            pass
        status = polled.value.json()
        if status["observations"] == collected:
            break
    fit = status["fit"]
    assert fit is not None and fit["focal_fitted"] and fit["k1"] is not None
    width = truth.image_size[0]
    focal = f"{fit['focal_px']:.0f} ± {fit['sigma']['focal_px']:.0f} px"
    page.locator("#selfcal-lens").get_by_text(focal).wait_for()
    shown = lens_rows(page)
    assert shown["focal length"].startswith(focal), shown
    assert shown["field of view"].startswith(f"{hfov_deg(fit['focal_px'], width):.1f} ± "), shown
    assert "horizontal" in shown["field of view"]
    assert shown["lens k1"].startswith(f"{fit['k1']:+.3f} ± {fit['sigma']['k1']:.3f}"), shown
    assert page.locator("#selfcal-commit").is_visible()
    keyed.screenshot("calibration-session-lens", docs=False)
    # Reloaded, the page follows the session it started.
    page.reload()
    page.locator("#selfcal-lens").get_by_text(focal).wait_for(timeout=60_000)
    assert page.locator("#selfcal-commit").is_visible()

    with page.expect_response(lambda r: r.url.endswith("/calibration/commit")) as answer:
        page.locator("#selfcal-commit").click()
    done = answer.value.json()
    assert answer.value.status == 200, done
    page.get_by_text("committed into the profile").wait_for()
    shown = lens_rows(page)
    lens = done["lens"]
    assert shown["focal length"].startswith(
        f"{lens['focal_px']:.0f} ± {done['sigma']['focal_px']:.0f} px"), shown
    assert shown["field of view"].startswith(f"{lens['hfov_deg']:.1f} ± "), shown
    assert shown["lens k1"].startswith(
        f"{lens['k1']:+.3f} ± {done['sigma']['k1']:.3f}"), shown
    assert lens["hfov_deg"] == pytest.approx(hfov_deg(lens["focal_px"], width), abs=0.01)
    # What the page shows is what the profile now holds.
    written = load_profile(calibrations / "scene.json")
    assert written.intrinsics.matrix()[0, 0] == pytest.approx(lens["focal_px"], abs=0.01)
    assert written.distortion.coefficients[0] == pytest.approx(lens["k1"], abs=1e-4)
    keyed.screenshot("calibration-committed-lens", docs=False)
    assert keyed.errors == []

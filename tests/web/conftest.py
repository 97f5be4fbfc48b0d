"""Real-browser fixtures: Debian's headless Chromium driven by Playwright for Python, against
a real uvicorn on 127.0.0.1 serving the shipped profiles (plus the rendered scene camera).

Chromium is installed here with apt-get when it is missing (Playwright's own browser
download cannot work on an offline network); the tests skip, saying why, only where that
install is impossible. Screenshots go to test-output/screenshots/; with
MOHE_DOCS_SCREENSHOTS=1 (``make screenshots``) the README's copies in docs/screenshots/
are rewritten too.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from browsing import KEY, Watched
from scenes import scene_profile
from support import REPO, live_server, make_settings, one_at_a_time

from app.api.app import create_app
from app.camera.store import save_profile
from app.detection.detector import Detector

VIEWPORT = {"width": 1360, "height": 860}


def _install_chromium() -> str | None:
    """The chromium binary, apt-installing Debian's package when it is missing."""
    found = shutil.which("chromium")
    if found or os.environ.get("MOHE_NO_APT"):
        return found
    apt = shutil.which("apt-get")
    if apt is None or os.geteuid() != 0:
        return None
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    install = [apt, "install", "-y", "-q", "--no-install-recommends", "chromium"]
    done = subprocess.run(install, env=env, capture_output=True, timeout=900, check=False)
    if done.returncode != 0:  # an empty or stale package list: refresh it once
        subprocess.run([apt, "update", "-q"], env=env, capture_output=True, timeout=600,
                       check=False)
        subprocess.run(install, env=env, capture_output=True, timeout=900, check=False)
    return shutil.which("chromium")


@pytest.fixture(scope="session")
def chromium_path() -> str:
    with one_at_a_time("apt"):  # one apt-get at a time, whatever the number of workers
        path = _install_chromium()
    if path is None:
        pytest.skip("headless Chromium is not installed and cannot be here "
                    "(needs root and apt-get: `apt-get install chromium`)")
    return path


@pytest.fixture(scope="module")
def browser(chromium_path: str) -> Iterator[Any]:
    """Chromium under Playwright's sync API, for one test module: the API runs an event
    loop on this thread while it is open, so it must be closed before other tests call
    ``asyncio.run``."""
    sync_api = pytest.importorskip(
        "playwright.sync_api", reason="Playwright for Python is missing: pip install -e '.[dev]'"
    )
    with sync_api.sync_playwright() as playwright:
        # --no-sandbox: the suite runs as root in CI, where Chromium's sandbox refuses to start.
        instance = playwright.chromium.launch(
            executable_path=chromium_path, args=["--no-sandbox", "--disable-gpu"]
        )
        yield instance
        instance.close()


@pytest.fixture(scope="module")
def calibrations(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The shipped profiles (copied: the tests edit ROIs) and the rendered scene camera."""
    folder = tmp_path_factory.mktemp("calibrations")
    for path in sorted((REPO / "calibrations").glob("*.json")):
        shutil.copy(path, folder / path.name)
    save_profile(scene_profile(), folder / "scene.json")
    return folder


@pytest.fixture(scope="module")
def server(calibrations: Path, detector: Detector) -> Iterator[str]:
    """A real uvicorn on 127.0.0.1 with an API key set, sharing the one detector session."""
    settings = make_settings(calibrations, api_key=KEY, default_camera=None)
    app = create_app(settings, loader=lambda spec, s: detector)
    with live_server(app) as url:
        yield url


@pytest.fixture
def watched(browser: Any, server: str) -> Iterator[Watched]:
    """A fresh browser context and page on the server, watched for errors and requests."""
    context = browser.new_context(viewport=VIEWPORT, base_url=server)
    page = context.new_page()
    page.set_default_timeout(15_000)
    w = Watched(page, server)
    page.on("console", lambda m: w.errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda exc: w.errors.append(f"uncaught: {exc}"))
    page.on("request", lambda r: w.requests.append(r.url))
    page.on("websocket", lambda ws: w.sockets.append(ws.url))
    yield w
    context.close()


@pytest.fixture
def keyed(watched: Watched) -> Watched:
    """The same page with the API key already typed this session."""
    watched.page.add_init_script(f"sessionStorage.setItem('mohe.apiKey', {KEY!r})")
    return watched

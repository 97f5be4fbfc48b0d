"""Another site's page in a real headless Chromium cannot drive the service, keyless as it runs
by default: two loopback servers, mohe and a plain static page server on another port (as
another site, ``evil.test``, and as another origin of the same site, ``127.0.0.1``). The
page tries a no-CORS POST to start a calibration and one to reload the cameras, and a
WebSocket to /events: the server refuses all three and nothing changes. The same script on
the service's own page is served, so the refusals are about the origin, not the requests.
"""

from __future__ import annotations

import logging
import re
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import httpx
import pytest
from support import live_server, make_settings

from app.api.app import create_app
from app.detection.detector import Detector

#: The page another site serves: it tries what a visitor's browser lets any page try.
ATTACK_PAGE = b"""<!doctype html><meta charset="utf-8"><title>elsewhere</title>
<script>
async function attack(mohe, mode) {
  const out = {};
  for (const [name, path] of [["calibration", "/cameras/scene/calibration"],
                              ["reload", "/cameras/reload"]]) {
    try {
      const r = await fetch(mohe + path, {method: "POST", mode: mode});
      out[name] = r.type === "opaque" ? "opaque" : r.status;
    } catch (e) {
      out[name] = "failed";
    }
  }
  out.events = await new Promise(resolve => {
    const ws = new WebSocket(mohe.replace("http:", "ws:") + "/events");
    ws.onmessage = m => { resolve(JSON.parse(m.data).type); ws.close(); };
    ws.onerror = () => resolve("refused");
    ws.onclose = e => resolve("closed " + e.code);
  });
  return out;
}
</script>"""


class _Page(BaseHTTPRequestHandler):
    def do_GET(self) -> None:
        self.send_response(200)
        self.send_header("Content-Type", "text/html; charset=utf-8")
        self.send_header("Content-Length", str(len(ATTACK_PAGE)))
        self.end_headers()
        self.wfile.write(ATTACK_PAGE)

    def log_message(self, format: str, *args: Any) -> None:
        pass


@pytest.fixture(scope="module")
def elsewhere() -> Iterator[int]:
    """The static page server's port (127.0.0.1)."""
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), _Page)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    try:
        yield httpd.server_address[1]
    finally:
        httpd.shutdown()
        httpd.server_close()


@pytest.fixture(scope="module")
def browser(chromium_path: str) -> Iterator[Any]:
    """Chromium where ``evil.test`` resolves to the loopback address (a second site)."""
    sync_api = pytest.importorskip(
        "playwright.sync_api", reason="Playwright for Python is missing: pip install -e '.[dev]'"
    )
    with sync_api.sync_playwright() as playwright:
        instance = playwright.chromium.launch(
            executable_path=chromium_path,
            args=["--no-sandbox", "--disable-gpu", "--host-resolver-rules=MAP evil.test 127.0.0.1"],
        )
        yield instance
        instance.close()


@pytest.fixture(scope="module")
def keyless(calibrations: Path, detector: Detector) -> Iterator[str]:
    """mohe on 127.0.0.1 with no API key (the default) and no CORS origins."""
    settings = make_settings(calibrations, default_camera=None)
    with live_server(create_app(settings, loader=lambda spec, s: detector)) as url:
        yield url


def _cross_site_refusals(base: str) -> int:
    text = httpx.get(f"{base}/metrics").text
    found = re.search(r'^mohe_limit_refusals_total\{limit="cross_site"\} (\S+)$', text, re.M)
    return int(float(found.group(1))) if found else 0


def _run(browser: Any, page_url: str, base: str, mode: str) -> dict[str, Any]:
    context = browser.new_context()
    try:
        page = context.new_page()
        page.set_default_timeout(15_000)
        page.goto(page_url)
        if "attack" not in page.evaluate("Object.keys(window)"):
            page.set_content(ATTACK_PAGE.decode())  # the service's own page: add the script
        result: dict[str, Any] = page.evaluate("([m, mode]) => attack(m, mode)", [base, mode])
        return result
    finally:
        context.close()


@pytest.mark.parametrize("host", ["evil.test", "127.0.0.1"], ids=["other-site", "other-port"])
def test_a_page_of_another_origin_cannot_start_a_calibration_reload_or_read_events(
    browser: Any, keyless: str, elsewhere: int, host: str, caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.INFO, logger="mohe")
    before = _cross_site_refusals(keyless)
    seen = _run(browser, f"http://{host}:{elsewhere}/", keyless, "no-cors")
    r = httpx.get(f"{keyless}/cameras/scene/calibration")
    assert r.status_code == 404, "a calibration session was started from another origin"
    reloads = [rec for rec in caplog.records if "cameras reloaded" in rec.getMessage()]
    assert reloads == [], "the cameras were reloaded from another origin"
    # The server refused all three before anything ran; the page learnt nothing (opaque
    # answers, a socket that never opened).
    assert _cross_site_refusals(keyless) - before == 3
    assert seen == {"calibration": "opaque", "reload": "opaque", "events": "refused"}


def test_the_same_script_on_the_services_own_page_is_served(
    browser: Any, keyless: str, elsewhere: int,
) -> None:
    before = _cross_site_refusals(keyless)
    seen = _run(browser, f"{keyless}/healthz", keyless, "same-origin")
    try:
        assert seen == {"calibration": 201, "reload": 200, "events": "subscribed"}
    finally:
        httpx.delete(f"{keyless}/cameras/scene/calibration")
    assert _cross_site_refusals(keyless) == before

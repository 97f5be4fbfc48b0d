"""CORS off unless MOHE_CORS_ORIGINS is set; request ids echoed and written to the logs."""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any
from urllib.parse import quote, unquote

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from scenes import scene_profile
from support import live_server, make_settings, serving
from websockets.exceptions import InvalidStatus
from websockets.protocol import State
from websockets.sync.client import connect
from websockets.typing import Origin

from app.api.app import create_app
from app.api.guard import is_own_origin
from app.camera.store import save_profile
from app.core.config import Settings
from app.detection.detector import Detector

DASHBOARD = "https://dashboard.example"
PREFLIGHT = {"Access-Control-Request-Method": "POST", "Access-Control-Request-Headers": "x-api-key"}


@pytest.fixture(scope="module")
def build(tmp_path_factory: pytest.TempPathFactory, detector: Detector) -> Callable[..., FastAPI]:
    folder: Path = tmp_path_factory.mktemp("calibrations")
    save_profile(scene_profile(), folder / "scene.json")

    def make(**overrides: Any) -> FastAPI:
        return create_app(make_settings(folder, **overrides), loader=lambda p, s: detector)

    return make


@pytest.fixture(scope="module")
def plain(build: Callable[..., FastAPI]) -> Iterator[TestClient]:
    with serving(build()) as client:
        yield client


@pytest.fixture(scope="module")
def with_cors(build: Callable[..., FastAPI]) -> Iterator[TestClient]:
    with serving(build(cors_origins=[DASHBOARD])) as client:
        yield client


def test_cors_is_off_by_default(plain: TestClient) -> None:
    pre = plain.options("/estimate", headers={"Origin": DASHBOARD, **PREFLIGHT})
    assert "access-control-allow-origin" not in pre.headers
    assert pre.status_code == 405
    get = plain.get("/cameras", headers={"Origin": DASHBOARD})
    assert get.status_code == 200 and "access-control-allow-origin" not in get.headers


def test_cors_allows_only_the_configured_origins(with_cors: TestClient) -> None:
    pre = with_cors.options("/estimate", headers={"Origin": DASHBOARD, **PREFLIGHT})
    assert pre.status_code == 200
    assert pre.headers["access-control-allow-origin"] == DASHBOARD
    get = with_cors.get("/cameras", headers={"Origin": DASHBOARD})
    assert get.headers["access-control-allow-origin"] == DASHBOARD
    assert "X-Request-ID" in get.headers["access-control-expose-headers"]
    other = with_cors.options("/estimate", headers={"Origin": "https://evil.example", **PREFLIGHT})
    assert other.status_code == 400 and "access-control-allow-origin" not in other.headers
    stranger = with_cors.get("/cameras", headers={"Origin": "https://evil.example"})
    assert "access-control-allow-origin" not in stranger.headers


def test_cors_origins_read_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MOHE_CORS_ORIGINS", f" {DASHBOARD} , http://localhost:3000,")
    assert Settings(_env_file=None).cors_origins == [DASHBOARD, "http://localhost:3000"]
    monkeypatch.delenv("MOHE_CORS_ORIGINS")
    assert Settings(_env_file=None).cors_origins == []


def test_wildcard_cors_refused_in_production(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MOHE_ENVIRONMENT", "production")
    monkeypatch.setenv("MOHE_API_KEY", "a-long-enough-key")
    monkeypatch.setenv("MOHE_CORS_ORIGINS", "*")
    with pytest.raises(ValueError, match="MOHE_CORS_ORIGINS"):
        Settings(_env_file=None)


@pytest.mark.parametrize("path,status", [("/cameras", 200), ("/cameras/nope", 404),
                                         ("/no/such/route", 404)])
def test_request_id_is_echoed_and_logged(
    path: str, status: int, plain: TestClient, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="mohe")
    r = plain.get(path, headers={"X-Request-ID": "cam-7f3a-0001"})
    assert r.status_code == status
    assert r.headers["X-Request-ID"] == "cam-7f3a-0001"
    assert any(
        f"request_id=cam-7f3a-0001 GET {path} {status}" in rec.getMessage()
        for rec in caplog.records
    )


def test_request_id_made_when_missing_or_unfit(plain: TestClient) -> None:
    made = {plain.get("/healthz").headers["X-Request-ID"] for _ in range(3)}
    assert len(made) == 3 and all(re.fullmatch(r"[0-9a-f]{32}", m) for m in made)
    # Too long or unprintable ids are replaced, so logs cannot be flooded or forged.
    for bad in ("x" * 65, "a\tb"):
        echoed = plain.get("/healthz", headers={"X-Request-ID": bad}).headers["X-Request-ID"]
        assert re.fullmatch(r"[0-9a-f]{32}", echoed)


EVIL = "http://evil.example"


def _start(client: TestClient, **headers: str) -> int:
    """Start a calibration of the scene camera as a page would; the status."""
    status: int = client.post("/cameras/scene/calibration", headers=headers).status_code
    if status == 201:
        assert client.delete("/cameras/scene/calibration").status_code == 200
    return status


@pytest.mark.parametrize("headers", [
    {"Origin": EVIL},
    {"Origin": EVIL, "Sec-Fetch-Site": "cross-site"},
    {"Sec-Fetch-Site": "cross-site"},  # a browser that left the Origin out
    {"Origin": "http://testserver:8001", "Sec-Fetch-Site": "same-site"},  # another port
    {"Origin": "null"},  # a sandboxed frame or a file:// page
])
def test_state_changing_requests_from_another_origin_are_refused(
    plain: TestClient, headers: dict[str, str],
) -> None:
    for method, path in [("POST", "/cameras/scene/calibration"), ("POST", "/cameras/reload"),
                         ("PUT", "/cameras/planted"), ("DELETE", "/cameras/scene")]:
        r = plain.request(method, path, headers={"Content-Type": "text/plain", **headers},
                          content=b"{}")
        assert r.status_code == 403, (method, path, r.text)
        assert r.json()["error"] == "cross_site_request"
        assert "MOHE_CORS_ORIGINS" in r.json()["detail"]
    assert plain.get("/cameras/scene/calibration").status_code == 404  # none was started
    assert plain.get("/cameras/planted").status_code == 404
    assert plain.get("/cameras/scene").status_code == 200
    metrics = plain.get("/metrics").text
    assert re.search(r'mohe_limit_refusals_total\{limit="cross_site"\} [1-9]', metrics)


@pytest.mark.parametrize("headers", [
    {},  # curl, the Python client: no browser headers at all
    {"Origin": "http://testserver"},  # the service's own pages
    {"Origin": "http://TestServer:80", "Sec-Fetch-Site": "same-origin"},
    {"Sec-Fetch-Site": "same-origin"},
    {"Sec-Fetch-Site": "none"},  # typed by the user
    {"Origin": "https://mohe.example", "X-Forwarded-Host": "mohe.example"},  # behind a proxy
])
def test_own_pages_and_non_browser_clients_may_change_state(
    plain: TestClient, headers: dict[str, str],
) -> None:
    assert _start(plain, **headers) == 201
    assert plain.post("/cameras/reload", headers=headers).status_code == 200


def test_configured_cors_origins_may_change_state(with_cors: TestClient) -> None:
    assert _start(with_cors, Origin=DASHBOARD, **{"Sec-Fetch-Site": "cross-site"}) == 201
    assert _start(with_cors, Origin=EVIL) == 403
    # Reading stays governed by CORS alone: the browser withholds what it may not show.
    assert with_cors.get("/cameras", headers={"Origin": EVIL}).status_code == 200


@pytest.mark.parametrize("path", ["/events", "/stream?camera=scene"])
def test_websockets_check_the_origin(
    build: Callable[..., FastAPI], path: str,
) -> None:
    settings = make_settings(Path("."), cors_origins=[DASHBOARD])
    with live_server(build(cors_origins=[DASHBOARD]), settings) as base:
        ws_url = base.replace("http://", "ws://") + path
        for origin in (EVIL, "http://127.0.0.1:1", "null"):
            with pytest.raises(InvalidStatus) as refused:
                connect(ws_url, origin=Origin(origin), open_timeout=10)
            assert refused.value.response.status_code == 403
            assert json.loads(refused.value.response.body)["error"] == "cross_site_request"
        for allowed in (None, Origin(base), Origin(DASHBOARD)):
            with connect(ws_url, origin=allowed, open_timeout=10) as ws:
                assert ws.protocol.state is State.OPEN


@pytest.mark.parametrize("stem", ['dock "2"', "dock\r\nSet-Cookie: x=1", "quai-é", "камера;1"])
def test_tracks_csv_file_name_survives_quotes_line_breaks_and_unicode(
    tmp_path: Path, detector: Detector, stem: str,
) -> None:
    save_profile(scene_profile(), tmp_path / f"{stem}.json")
    app = create_app(make_settings(tmp_path, default_camera=None), loader=lambda p, s: detector)
    with serving(app) as client:
        r = client.get(f"/cameras/{quote(stem, safe='')}/tracks", params={"format": "csv"})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("text/csv")
    assert "set-cookie" not in r.headers
    disposition = r.headers["content-disposition"]
    assert disposition.isascii() and disposition.isprintable()
    kind, plain, extended = (part.strip() for part in disposition.split(";"))
    assert kind == "inline"
    name = plain.removeprefix("filename=")
    assert name.startswith('"') and name.endswith('"') and '"' not in name[1:-1]
    assert "\\" not in name and name.endswith('-tracks.csv"')
    # RFC 6266 / RFC 8187: the exact name, percent-encoded UTF-8, for clients that read it.
    assert extended.startswith("filename*=UTF-8''")
    assert unquote(extended.removeprefix("filename*=UTF-8''")) == f"{stem}-tracks.csv"


@pytest.mark.parametrize(("origin", "hosts", "own"), [
    ("http://mohe.local", ["mohe.local:80"], True),
    ("https://mohe.local", ["mohe.local"], True),
    ("http://[::1]:8000", ["[::1]:8000"], True),
    ("http://MOHE.local:8000", ["mohe.local:8000"], True),
    ("http://mohe.local:8001", ["mohe.local:8000"], False),
    ("https://mohe.local", ["mohe.local:80"], False),
    ("http://mohe.local.evil.example", ["mohe.local"], False),
    ("http://mohe.local:99999", ["mohe.local:99999"], False),  # not a port: never own
    ("null", ["null"], False),
    ("mohe.local", ["mohe.local"], False),
])
def test_own_origin_compares_host_and_port_with_default_ports(
    origin: str, hosts: list[str], own: bool,
) -> None:
    assert is_own_origin(origin, hosts) is own

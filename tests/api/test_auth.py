"""API-key mode (MOHE_API_KEY): 401 without or with a wrong key, health exempt, WebSocket
refused with a JSON 401 at the handshake (before it is accepted, so no frame is ever read),
the comparison in constant time, and the key never written to a log."""

from __future__ import annotations

import hmac
import json
import logging
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import pytest
from fastapi import FastAPI
from scenes import scene_profile
from starlette.testclient import WebSocketDenialResponse
from support import live_server, make_settings, serving
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from app.api.app import create_app
from app.camera.store import save_profile
from app.client import MoheAPIError, MoheClient
from app.detection.detector import Detector

KEY = "k3y-for-the-tests-0123456789"
WRONG = "not-the-key-9876543210"



@pytest.fixture(scope="module")
def keyed_app(
    tmp_path_factory: pytest.TempPathFactory, detector: Detector
) -> Callable[[], FastAPI]:
    folder: Path = tmp_path_factory.mktemp("calibrations")
    save_profile(scene_profile(), folder / "scene.json")
    return lambda: create_app(
        make_settings(folder, api_key=KEY), loader=lambda path, settings: detector
    )


@pytest.fixture(scope="module")
def server(keyed_app: Callable[[], FastAPI]) -> Iterator[str]:
    with live_server(keyed_app()) as url:
        yield url


@pytest.fixture
def http(server: str) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server, timeout=30) as c:
        yield c


PROTECTED = [("POST", "/estimate"), ("GET", "/cameras"), ("GET", "/cameras/scene"),
             ("GET", "/cameras/scene/latest"), ("GET", "/metrics")]
BAD_HEADERS = {
    "no key": {},
    "wrong X-API-Key": {"X-API-Key": WRONG},
    "wrong Bearer": {"Authorization": f"Bearer {WRONG}"},
    "key with another scheme": {"Authorization": f"Basic {KEY}"},
    "Bearer without a token": {"Authorization": "Bearer"},
    "key prefix only": {"X-API-Key": KEY[:-1]},
    "key plus a byte": {"X-API-Key": KEY + "x"},
}


@pytest.mark.parametrize("method,path", PROTECTED)
@pytest.mark.parametrize("name", list(BAD_HEADERS))
def test_protected_routes_refuse_without_the_right_key(
    method: str, path: str, name: str, http: httpx.Client, frame_jpeg: bytes
) -> None:
    content = frame_jpeg if method == "POST" else None
    r = http.request(method, path, content=content, headers=BAD_HEADERS[name])
    assert r.status_code == 401, r.text
    assert r.json()["error"] == "unauthorized"
    assert r.headers["WWW-Authenticate"] == 'Bearer realm="mohe"'
    assert WRONG not in r.text and KEY not in r.text


@pytest.mark.parametrize(
    "headers", [{"X-API-Key": KEY}, {"Authorization": f"Bearer {KEY}"},
                {"Authorization": f"bearer   {KEY}"}],
    ids=["X-API-Key", "Bearer", "bearer, spaces"],
)
def test_the_right_key_is_served(
    headers: dict[str, str], http: httpx.Client, frame_jpeg: bytes
) -> None:
    r = http.post("/estimate", content=frame_jpeg, headers=headers)
    assert r.status_code == 200, r.text
    assert any(o["label"] == "person" for o in r.json()["objects"])
    assert http.get("/cameras", headers=headers).status_code == 200
    assert http.get("/metrics", headers=headers).text.startswith("# HELP")


@pytest.mark.parametrize("path", ["/healthz", "/readyz"])
def test_health_endpoints_are_exempt(path: str, http: httpx.Client) -> None:
    assert http.get(path).status_code == 200


def test_openapi_document_stays_readable(http: httpx.Client) -> None:
    # The schema describes the service, not its data: left open so clients can be generated.
    assert http.get("/openapi.json").json()["info"]["title"] == "mohe"


def test_keys_are_compared_in_constant_time(
    http: httpx.Client, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen: list[tuple[bytes, bytes]] = []
    real = hmac.compare_digest

    def spy(a: bytes, b: bytes) -> bool:
        seen.append((a, b))
        return real(a, b)

    monkeypatch.setattr(hmac, "compare_digest", spy)
    assert http.get("/cameras", headers={"X-API-Key": WRONG}).status_code == 401
    assert http.get("/cameras", headers={"X-API-Key": KEY}).status_code == 200
    assert seen == [(WRONG.encode(), KEY.encode()), (KEY.encode(), KEY.encode())]


def _ws_url(server: str) -> str:
    return server.replace("http://", "ws://") + "/stream?camera=scene"


@pytest.mark.parametrize(
    "headers", [{}, {"X-API-Key": WRONG}, {"Authorization": f"Bearer {WRONG}"}],
    ids=["no key", "wrong key", "wrong bearer"],
)
def test_stream_refused_at_the_handshake_with_a_json_401(
    server: str, headers: dict[str, str]
) -> None:
    with pytest.raises(InvalidStatus) as info:
        connect(_ws_url(server), additional_headers=headers, open_timeout=10)
    response = info.value.response
    assert response.status_code == 401
    assert response.headers["Content-Type"] == "application/json"
    assert response.headers["WWW-Authenticate"].startswith("Bearer")
    body = json.loads(response.body)
    assert body["error"] == "unauthorized" and "API key" in body["detail"]
    assert WRONG not in body["detail"]


@pytest.mark.parametrize("headers", [{"X-API-Key": KEY}, {"Authorization": f"Bearer {KEY}"}],
                         ids=["X-API-Key", "Bearer"])
def test_stream_served_with_the_key(
    server: str, headers: dict[str, str], frame_jpeg: bytes
) -> None:
    with connect(_ws_url(server), additional_headers=headers, open_timeout=10) as ws:
        ws.send(frame_jpeg)
        message = ws.recv(timeout=30)
    assert '"objects"' in str(message)


def test_the_key_never_reaches_the_logs(
    keyed_app: Callable[[], FastAPI], frame_jpeg: bytes, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG)
    with serving(keyed_app()) as client:
        for headers in ({"X-API-Key": KEY}, {"Authorization": f"Bearer {KEY}"},
                        {"X-API-Key": WRONG}, {}):
            client.post("/estimate", content=frame_jpeg, headers=headers)
            client.get("/cameras", headers=headers)
        # A client that puts the key where it does not belong: the query string.
        client.get(f"/cameras?api_key={KEY}")
        with (
            pytest.raises(WebSocketDenialResponse),
            client.websocket_connect("/stream", headers={"X-API-Key": WRONG}),
        ):
            pass
    # The server's records only: the test's own HTTP client logs the URLs it sends.
    text = "\n".join(
        r.getMessage() for r in caplog.records if not r.name.startswith(("httpx", "httpcore"))
    )
    assert "request_id=" in text  # the request log was captured, so its absence means something
    assert KEY not in text and WRONG not in text


def test_the_client_reports_a_refused_stream_as_an_api_error(server: str) -> None:
    with (
        pytest.raises(MoheAPIError) as info,
        MoheClient(server, api_key=WRONG) as client,
        client.stream(camera="scene"),
    ):
        pass
    assert info.value.status == 401 and info.value.code == "unauthorized"

"""Behind a trusted reverse proxy, the app knows each client by the address the proxy
forwarded it for, as the budgets do (one resolution, `TrustedProxies.client_of`): the frame
admission takes turns between those clients, and the per-address stream limit counts each
of them. A peer that is not a listed proxy is known by its own address whatever its
``X-Forwarded-For`` says, loopback included."""

from __future__ import annotations

import contextlib
import json
import socket
from collections.abc import Callable
from pathlib import Path

import httpx
import pytest
from fastapi import FastAPI
from support import live_server, make_settings
from websockets.exceptions import InvalidStatus
from websockets.sync.client import ClientConnection, connect

from app.pipeline.service import MeasureService

PROXY = "127.0.0.4"


def _client(url: str, address: str) -> httpx.Client:
    return httpx.Client(base_url=url, timeout=30,
                        transport=httpx.HTTPTransport(local_address=address))


def _ws(url: str, source: str, forwarded: str) -> ClientConnection:
    parsed = httpx.URL(url)
    sock = socket.create_connection((parsed.host, parsed.port), timeout=10,
                                    source_address=(source, 0))
    return connect(url.replace("http://", "ws://") + "/stream?camera=scene", sock=sock,
                   open_timeout=10, additional_headers={"X-Forwarded-For": forwarded})


def _admitted(app: FastAPI) -> list[str | None]:
    service: MeasureService = app.state.mohe
    return list(service.admission.clients)


def test_frames_through_a_trusted_proxy_take_turns_as_their_clients(
    calibrations: Path, app_for: Callable[..., FastAPI], frame_jpeg: bytes
) -> None:
    app = app_for()
    settings = make_settings(calibrations, trusted_proxies=[PROXY])
    with live_server(app, settings) as url, _client(url, PROXY) as proxy:
        for client in ("203.0.113.9", "198.51.100.7"):
            r = proxy.post("/estimate", params={"camera": "scene"}, content=frame_jpeg,
                           headers={"Content-Type": "image/jpeg", "X-Forwarded-For": client})
            assert r.status_code == 200, r.text
        assert _admitted(app)[-2:] == ["203.0.113.9", "198.51.100.7"]


@pytest.mark.parametrize("peer", ["127.0.0.1", "127.0.0.5"])
def test_a_peer_that_is_no_trusted_proxy_is_admitted_as_itself(
    calibrations: Path, app_for: Callable[..., FastAPI], frame_jpeg: bytes, peer: str
) -> None:
    app = app_for()
    settings = make_settings(calibrations, trusted_proxies=[PROXY])
    with live_server(app, settings) as url, _client(url, peer) as direct:
        r = direct.post("/estimate", params={"camera": "scene"}, content=frame_jpeg,
                        headers={"Content-Type": "image/jpeg", "X-Forwarded-For": "192.0.2.1"})
        assert r.status_code == 200, r.text
        assert _admitted(app)[-1] == peer


def test_stream_limit_per_client_counts_forwarded_clients_and_not_spoofed_ones(
    calibrations: Path, app_for: Callable[..., FastAPI]
) -> None:
    app = app_for(max_streams_per_client=1)
    settings = make_settings(calibrations, trusted_proxies=[PROXY], max_streams_per_client=1)
    with live_server(app, settings) as url, contextlib.ExitStack() as held:
        # Two clients through the proxy: one stream each.
        held.enter_context(_ws(url, PROXY, "203.0.113.9"))
        held.enter_context(_ws(url, PROXY, "198.51.100.7"))
        # A loopback peer naming someone else is still itself: its second stream is refused.
        held.enter_context(_ws(url, "127.0.0.1", "192.0.2.1"))
        with pytest.raises(InvalidStatus) as info:
            held.enter_context(_ws(url, "127.0.0.1", "192.0.2.2"))
        assert info.value.response.status_code == 429
        body = json.loads(info.value.response.body)
        assert body["error"] == "too_many_streams_per_client"
        assert "127.0.0.1" in body["detail"]

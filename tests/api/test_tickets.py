"""Browser WebSocket auth: a single-use, short-lived ticket from POST /ws-ticket, passed as
a Sec-WebSocket-Protocol token, on a real uvicorn; never the key in the URL."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import orjson
import pytest
from scenes import encode, render_person, scene_profile
from support import ManualClock, live_server, make_settings
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from app.api.app import create_app
from app.api.tickets import MAX_OUTSTANDING, TicketBook
from app.camera.store import save_profile
from app.detection.detector import Detector

KEY = "ticket-test-key-0123456789"


def test_a_ticket_redeems_once() -> None:
    book = TicketBook()
    ticket = book.issue()
    assert book.redeem(ticket)
    assert not book.redeem(ticket)
    assert not book.redeem("never-issued")


def test_a_ticket_expires() -> None:
    clock = ManualClock()
    book = TicketBook(ttl_s=30.0, clock=clock)
    early, late = book.issue(), book.issue()
    clock.now += 29.9
    assert book.redeem(early)
    clock.now += 0.2
    assert not book.redeem(late)


def test_outstanding_tickets_are_bounded() -> None:
    clock = ManualClock()
    book = TicketBook(clock=clock)
    first = book.issue()
    for _ in range(MAX_OUTSTANDING + 50):
        book.issue()
    assert len(book) == MAX_OUTSTANDING
    assert not book.redeem(first)  # the oldest was forgotten
    clock.now += 31.0
    book.issue()  # expired ones are pruned on the next issue
    assert len(book) == 1


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory, detector: Detector) -> Iterator[str]:
    folder: Path = tmp_path_factory.mktemp("calibrations")
    save_profile(scene_profile(), folder / "scene.json")
    app = create_app(make_settings(folder, api_key=KEY), loader=lambda spec, settings: detector)
    with live_server(app) as url:
        yield url


def _ticket(server: str) -> list[str]:
    response = httpx.post(f"{server}/ws-ticket", headers={"X-API-Key": KEY})
    assert response.status_code == 200
    body = response.json()
    assert body["expires_in_s"] == 30.0
    protocols: list[str] = body["protocols"]
    assert protocols[0] == "mohe" and protocols[1] == "mohe.ticket." + body["ticket"]
    return protocols


def _ws(server: str) -> str:
    return server.replace("http://", "ws://") + "/stream?camera=scene"


def test_ticket_endpoint_needs_the_key(server: str) -> None:
    response = httpx.post(f"{server}/ws-ticket")
    assert response.status_code == 401
    assert response.json()["error"] == "unauthorized"


def test_stream_with_a_ticket_measures_and_echoes_the_subprotocol(server: str) -> None:
    frame = encode(render_person(scene_profile(), distance_m=7.0, height_m=1.75))
    with connect(_ws(server), subprotocols=_ticket(server), max_size=None) as ws:  # type: ignore[arg-type]
        assert ws.subprotocol == "mohe"
        ws.send(frame)
        result = orjson.loads(ws.recv(timeout=30))
    heights = [o["height_m"] for o in result["objects"] if o["height_m"] is not None]
    assert heights and abs(heights[0] - 1.75) < 0.1


@pytest.mark.parametrize("case", ["reused", "forged", "none"])
def test_stream_refuses_a_used_forged_or_missing_ticket(server: str, case: str) -> None:
    protocols = _ticket(server)
    if case == "reused":
        with connect(_ws(server), subprotocols=protocols):  # type: ignore[arg-type]
            pass
    elif case == "forged":
        protocols = ["mohe", "mohe.ticket.made-up-by-the-client"]
    else:
        protocols = ["mohe"]
    # Refused at the handshake (app.api.guard), before the socket is accepted.
    with pytest.raises(InvalidStatus) as refused:
        connect(_ws(server), subprotocols=protocols)  # type: ignore[arg-type]
    assert refused.value.response.status_code == 401
    body = orjson.loads(refused.value.response.body)
    assert body["error"] == "unauthorized"
    if case != "none":
        assert "ticket" in body["detail"]


def test_key_header_still_works_for_programs(server: str) -> None:
    with connect(_ws(server), additional_headers={"X-API-Key": KEY}) as ws:
        assert ws.subprotocol is None
        ws.send(b"not an image")
        message = orjson.loads(ws.recv(timeout=10))
    assert message["seq"] == 1 and message["error"]["error"] == "not_an_image"


def test_a_key_in_the_url_is_not_accepted(server: str) -> None:
    with pytest.raises(InvalidStatus) as refused:
        connect(_ws(server) + f"&api_key={KEY}")
    assert refused.value.response.status_code == 401

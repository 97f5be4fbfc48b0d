"""Per-address budgets of the server (app.server.budget): an address that floods the service
with requests it refuses, or with camera management writes, is answered 429 from its
request's head (Retry-After, Connection: close, a JSON body naming the setting), while
other addresses are served; the budget refills; the settings are validated."""

from __future__ import annotations

import json
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, cast

import httpx
import pytest
from fastapi import FastAPI
from pydantic import ValidationError
from scenes import scene_profile
from support import ManualClock, StandInDetector, live_server, make_settings

from app.camera.store import profile_json
from app.core.config import Settings
from app.detection.detector import Detector
from app.pipeline.detector_sessions import DetectorSpec
from app.pipeline.plan import DetectorLike
from app.server.budget import AddressBudget, TrustedProxies

KEY = "budget-test-key-0123456789"


def test_a_bucket_gives_its_burst_then_refills_at_its_rate() -> None:
    clock = ManualClock()
    budget = AddressBudget(2.0, 3, setting="MOHE_X_RATE", burst_setting="MOHE_X_BURST",
                           clock=clock)
    assert [budget.take("a") for _ in range(3)] == [None, None, None]
    assert budget.take("a") == pytest.approx(0.5)  # 2 per second: one in 0.5 s
    assert budget.take("b") is None  # another address has its own
    clock.now += 0.5
    assert budget.take("a") is None
    assert budget.take("a") is not None
    clock.now += 60
    assert budget.tokens("a") == 3  # never more than the burst
    assert "MOHE_X_RATE" in budget.describe() and "MOHE_X_BURST" in budget.describe()


def test_a_zero_rate_is_no_limit_and_addresses_are_forgotten_past_the_cap() -> None:
    off = AddressBudget(0, 1, setting="R", burst_setting="B")
    assert all(off.take("a") is None for _ in range(1000))
    clock = ManualClock()
    budget = AddressBudget(1.0, 2, setting="R", burst_setting="B", clock=clock,
                           max_addresses=10)
    for k in range(100):
        budget.spend(f"10.0.0.{k}", 2)
    assert len(budget._buckets) <= 10
    assert budget.retry_after("10.0.0.99") is not None  # the newest is remembered


@pytest.mark.parametrize("name", ["refusal_rate", "manage_rate"])
@pytest.mark.parametrize("value", ["-1", "nan", "inf", "fast"])
def test_a_bad_rate_is_refused_naming_the_setting(name: str, value: str) -> None:
    values: dict[str, Any] = {name: value}
    with pytest.raises(ValidationError, match=f"MOHE_{name.upper()}"):
        Settings(_env_file=None, **values)


@pytest.mark.parametrize("name", ["refusal_burst", "manage_burst"])
def test_a_burst_under_one_is_refused(name: str) -> None:
    values: dict[str, Any] = {name: 0}
    with pytest.raises(ValidationError, match=name):
        Settings(_env_file=None, **values)


def test_the_defaults_limit_and_zero_turns_them_off(monkeypatch: pytest.MonkeyPatch) -> None:
    settings = Settings(_env_file=None)
    assert settings.refusal_rate > 0 and settings.manage_rate > 0
    monkeypatch.setenv("MOHE_MANAGE_RATE", "0")
    monkeypatch.setenv("MOHE_REFUSAL_RATE", "0")
    off = Settings(_env_file=None)
    assert off.manage_rate == 0 and off.refusal_rate == 0


def test_a_trusted_proxy_s_requests_count_against_the_client_it_forwarded_them_for() -> None:
    proxies = TrustedProxies(["10.0.0.0/8", "127.0.0.1"])
    # nginx appends the address it saw: the right-most hop that is not a proxy is the client.
    assert proxies.client_of("10.1.2.3", ["203.0.113.9"]) == "203.0.113.9"
    assert proxies.client_of("127.0.0.1", ["6.6.6.6, 203.0.113.9, 10.0.0.7"]) == "203.0.113.9"
    # What the client wrote to the left of it is never believed, nor a header from a
    # peer that is not a proxy.
    assert proxies.client_of("198.51.100.1", ["203.0.113.9"]) == "198.51.100.1"
    assert proxies.client_of("10.1.2.3", []) == "10.1.2.3"
    assert not TrustedProxies().trusts("127.0.0.1")


@pytest.mark.parametrize("value", ["10.0.0.0/33", "nginx", "1.2.3.4/8/1"])
def test_a_trusted_proxy_that_is_not_an_address_is_refused_naming_the_setting(
    value: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MOHE_TRUSTED_PROXIES", f"127.0.0.1,{value}")
    with pytest.raises(ValidationError, match="MOHE_TRUSTED_PROXIES"):
        Settings(_env_file=None)
    monkeypatch.setenv("MOHE_TRUSTED_PROXIES", "127.0.0.1, 10.0.0.0/8")
    assert Settings(_env_file=None).trusted_proxies == ["127.0.0.1", "10.0.0.0/8"]


# --- a real server on loopback ---------------------------------------------------------------

RATE = 20.0  # per second: a token back within 50 ms, so the refill test is quick


@pytest.fixture
def budgeted(calibrations: Path, app_for: Callable[..., FastAPI]) -> Iterator[str]:
    settings = make_settings(calibrations, api_key=KEY, refusal_rate=RATE, refusal_burst=3,
                             manage_rate=RATE, manage_burst=2)
    with live_server(app_for(api_key=KEY), settings) as url:
        yield url


def client_from(url: str, address: str, **kwargs: object) -> httpx.Client:
    return httpx.Client(base_url=url, timeout=10,
                        transport=httpx.HTTPTransport(local_address=address), **kwargs)  # type: ignore[arg-type]


def assert_throttled(response: httpx.Response, setting: str) -> None:
    assert response.status_code == 429, response.text
    body = response.json()
    assert body["error"] == "too_many_requests"
    assert setting in body["detail"]
    assert int(response.headers["retry-after"]) >= 1
    assert response.headers["connection"] == "close"


def test_an_address_flooding_refused_requests_gets_429_while_others_are_served(
    budgeted: str,
) -> None:
    with client_from(budgeted, "127.0.0.2") as flooder, \
            client_from(budgeted, "127.0.0.3", headers={"X-API-Key": KEY}) as other:
        statuses = [flooder.get("/cameras").status_code for _ in range(3)]  # no key: 401
        assert statuses == [401, 401, 401]
        throttled = flooder.get("/cameras")
        assert_throttled(throttled, "MOHE_REFUSAL_RATE")
        # A fresh connection of the same address is refused too, before its request is read.
        assert_throttled(flooder.get("/healthz"), "MOHE_REFUSAL_RATE")
        assert other.get("/cameras").status_code == 200
        time.sleep(1.5 / RATE)  # the budget refills
        assert flooder.get("/cameras").status_code == 401


def test_refused_websocket_handshakes_count_and_the_next_is_refused_before_the_upgrade(
    budgeted: str,
) -> None:
    port = int(budgeted.rsplit(":", 1)[1])
    handshake = (b"GET /stream HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\n"
                 b"Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                 b"Sec-WebSocket-Version: 13\r\n\r\n")

    def status() -> bytes:
        with socket.create_connection(("127.0.0.1", port), timeout=10,
                                      source_address=("127.0.0.4", 0)) as sock:
            sock.sendall(handshake)
            return sock.recv(65536).split(b"\r\n", 1)[0]

    assert [status() for _ in range(3)] == [b"HTTP/1.1 401 Unauthorized"] * 3
    assert status() == b"HTTP/1.1 429 Too Many Requests"


def test_management_writes_over_the_budget_get_429_before_the_body_is_read(
    budgeted: str,
) -> None:
    port = int(budgeted.rsplit(":", 1)[1])
    with client_from(budgeted, "127.0.0.5", headers={"X-API-Key": KEY}) as admin:
        # Two writes in the burst (refused or not, each is a write); reads are not counted.
        assert admin.delete("/cameras/nothing-here").status_code == 404
        assert admin.post("/cameras/reload").status_code == 200
        assert admin.get("/cameras").status_code == 200
        # The third declares a 10 MB body and sends none of it: answered at once.
        with socket.create_connection(("127.0.0.1", port), timeout=10,
                                      source_address=("127.0.0.5", 0)) as sock:
            sock.sendall(b"PUT /cameras/x HTTP/1.1\r\nHost: x\r\nContent-Type: "
                         b"application/json\r\nContent-Length: 10000000\r\nX-API-Key: "
                         + KEY.encode() + b"\r\n\r\n")
            answer = sock.recv(65536)
        assert answer.startswith(b"HTTP/1.1 429 "), answer[:200]
        assert b"MOHE_MANAGE_RATE" in answer and b"retry-after: " in answer.lower()
        # A quoted path is the same route: counted too.
        assert_throttled(admin.post("/%63ameras/reload"), "MOHE_MANAGE_RATE")
        assert admin.get("/cameras").status_code == 200
    with client_from(budgeted, "127.0.0.6", headers={"X-API-Key": KEY}) as other:
        assert other.post("/cameras/reload").status_code == 200


def test_a_slow_management_write_costs_more_of_the_budget_than_a_quick_one(
    calibrations: Path, app_for: Callable[..., FastAPI], detector: Detector,
) -> None:
    """A PUT that loads a detector session for 0.35 s counts 1 + 3 of a burst of 5: the
    address has at most one write left, where three quick writes would have passed."""

    def slow_sessions(spec: DetectorSpec, settings: Settings) -> DetectorLike:
        if spec.input_size is not None:
            time.sleep(0.35)
        # A stand-in, which has no other input sizes to give: every size is a load.
        return cast(DetectorLike, StandInDetector(detector))

    settings = make_settings(calibrations, api_key=KEY, manage_rate=0.01, manage_burst=5)
    app = app_for(api_key=KEY, loader=slow_sessions)
    body = json.loads(profile_json(scene_profile()))
    body.pop("id", None)
    body["detector"] = {"input_mode": "fixed", "input_size": 320}
    with live_server(app, settings) as url, \
            client_from(url, "127.0.0.7", headers={"X-API-Key": KEY}) as admin:
        assert admin.put("/cameras/slow", json=body).status_code == 201
        statuses = [admin.post("/cameras/reload").status_code for _ in range(2)]
    assert 429 in statuses, statuses


def test_behind_a_trusted_proxy_one_client_s_flood_leaves_the_others_served(
    calibrations: Path, app_for: Callable[..., FastAPI],
) -> None:
    """Through a proxy every request comes from its address: with the proxy trusted, the
    client named by X-Forwarded-For is the one throttled, and another client through the
    same proxy (the same connection, even) is served."""
    settings = make_settings(calibrations, api_key=KEY, refusal_rate=RATE, refusal_burst=3,
                             trusted_proxies=["127.0.0.4"])
    with live_server(app_for(api_key=KEY), settings) as url, \
            client_from(url, "127.0.0.4") as proxy:
        flood = {"X-Forwarded-For": "203.0.113.9"}
        other = {"X-Forwarded-For": "198.51.100.7", "X-API-Key": KEY}
        assert [proxy.get("/cameras", headers=flood).status_code for _ in range(3)] == [401] * 3
        assert_throttled(proxy.get("/cameras", headers=flood), "MOHE_REFUSAL_RATE")
        assert "203.0.113.9" in proxy.get("/cameras", headers=flood).json()["detail"]
        assert proxy.get("/cameras", headers=other).status_code == 200
        # A client that is not a trusted proxy cannot pass its flood off as someone else's.
        with client_from(url, "127.0.0.5") as direct:
            spoofed = [direct.get("/cameras", headers={"X-Forwarded-For": f"192.0.2.{k}"})
                       for k in range(4)]
            assert [r.status_code for r in spoofed] == [401, 401, 401, 429]


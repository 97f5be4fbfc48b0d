"""The fleet settings: defaults that leave a single process unchanged, clear refusals."""

from __future__ import annotations

import socket

import pytest
from pydantic import ValidationError

from app.core.config import Settings
from app.fleet.client import default_replica_id


def test_without_redis_url_fleet_mode_is_off_with_the_documented_defaults(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    for name in ("REDIS_URL", "LEASE_TTL_S", "MAX_CAMERAS", "REPLICA_ID"):
        monkeypatch.delenv(f"MOHE_{name}", raising=False)
    s = Settings()
    assert s.redis_url is None and s.replica_id is None and s.max_cameras is None
    assert s.lease_ttl_s == 10.0


def test_fleet_settings_are_read_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MOHE_REDIS_URL", "redis://redis:6379/0")
    monkeypatch.setenv("MOHE_LEASE_TTL_S", "4")
    monkeypatch.setenv("MOHE_MAX_CAMERAS", "150")
    monkeypatch.setenv("MOHE_REPLICA_ID", "mohe-1")
    s = Settings()
    assert (s.redis_url, s.lease_ttl_s, s.max_cameras, s.replica_id) == (
        "redis://redis:6379/0", 4.0, 150, "mohe-1",
    )


@pytest.mark.parametrize(
    "env,value,message",
    [
        ("MOHE_REDIS_URL", "http://redis:6379", "MOHE_REDIS_URL must look like redis://"),
        ("MOHE_REDIS_URL", "redis-host:6379", "MOHE_REDIS_URL must look like redis://"),
        ("MOHE_LEASE_TTL_S", "2", "greater than or equal to 3"),
        ("MOHE_MAX_CAMERAS", "0", "greater than or equal to 1"),
        ("MOHE_REPLICA_ID", "pod/1", "MOHE_REPLICA_ID may hold only"),
    ],
)
def test_a_bad_fleet_setting_is_refused_naming_it(
    monkeypatch: pytest.MonkeyPatch, env: str, value: str, message: str
) -> None:
    monkeypatch.setenv(env, value)
    with pytest.raises(ValidationError, match=message) as err:
        Settings()
    assert env.removeprefix("MOHE_").lower() in str(err.value)


def test_a_blank_redis_url_means_fleet_mode_off(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MOHE_REDIS_URL", "  ")
    assert Settings().redis_url is None


def test_the_default_replica_id_is_the_hostname_plus_a_boot_nonce() -> None:
    a, b = default_replica_id(), default_replica_id()
    assert a != b, "two boots under one hostname must be two members"
    host = "".join(c if c.isalnum() or c in "-_." else "-" for c in socket.gethostname())
    assert a.startswith(host[:96] + "-")
    assert "/" not in a

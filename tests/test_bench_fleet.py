"""The fleet bench's projection to 1,000 cameras: how the measured figures scale."""

from __future__ import annotations

import pytest

from bench.bench_fleet import Traffic, fit_traffic, projection


def test_the_fit_separates_per_camera_per_replica_and_per_pair_commands() -> None:
    truth = Traffic(per_camera=2.5, per_replica=4.0, per_pair=1.5)
    counts = {n: truth.calls_per_s(6, n) for n in (1, 2, 3)}
    got = fit_traffic(6, counts)
    assert got.per_camera == pytest.approx(2.5)
    assert got.per_replica == pytest.approx(4.0)
    assert got.per_pair == pytest.approx(1.5)


def test_a_term_the_noise_makes_negative_is_left_out() -> None:
    # the pair term comes out negative from these counts: refitted without it
    got = fit_traffic(6, {1: 20.0, 2: 26.0, 3: 30.0})
    assert got.per_pair == 0.0 and got.per_replica > 0 and got.per_camera > 0
    assert got.calls_per_s(6, 2) == pytest.approx(26.0, rel=0.1)


def test_the_projection_grows_with_cameras_but_not_the_capped_stream() -> None:
    traffic = Traffic(per_camera=1.0, per_replica=2.0, per_pair=0.5)
    common = {"writes_per_frame": 1.2, "per_camera_bytes": 70_000.0, "per_event_bytes": 270.0,
              "fleet_wide_bytes": 5_000.0, "fps": 1.0, "events_cap": 10_000}
    small = projection(traffic, cameras=100, replicas=10, **common)  # type: ignore[arg-type]
    big = projection(traffic, cameras=1000, replicas=100, **common)  # type: ignore[arg-type]
    assert big["lease_status_calls_per_s"] == pytest.approx(1000 + 2 * 100 + 0.5 * 100**2)
    assert big["event_writes_per_s"] == pytest.approx(1200.0)
    assert big["stream_bytes"] == small["stream_bytes"] == pytest.approx(2_700_000.0)
    assert big["bytes"] == pytest.approx(70_000_000 + 2_700_000 + 5_000)
    assert big["stream_holds_s"] == pytest.approx(10_000 / 1200)
    # every replica reads every event
    assert big["event_read_bytes_per_s"] == pytest.approx(1200 * 100 * 270.0)

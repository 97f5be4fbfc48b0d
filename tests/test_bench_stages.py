"""bench_stages' residuals: the time left outside the stages is each request's own."""

from __future__ import annotations

import pytest

from bench.bench_stages import summarise


def _request(inference: float, postprocess: float, *, hops: float = 2.0,
             http: float = 3.0) -> tuple[float, dict[str, float]]:
    stages = {"decode": 3.0, "preprocess": 4.0, "inference": inference,
              "postprocess": postprocess, "geometry": 1.0}
    total = sum(stages.values()) + hops
    return total + http, stages | {"total": total}


def test_the_spread_of_the_stages_is_not_counted_as_hops() -> None:
    # Every request spends 2 ms between its stages and 3 ms in HTTP; the session runs
    # spread from 40 to 200 ms, as they do on a busy machine, and the post-processing
    # apart from them. The median total less the stages' medians would say 7 ms of hops.
    samples = [_request(40.0, 10.0), _request(45.0, 2.0), _request(190.0, 2.0),
               _request(200.0, 2.0), _request(42.0, 10.0)]
    got = summarise(samples)
    assert got["hops"] == pytest.approx(2.0)
    assert got["http"] == pytest.approx(3.0)
    assert got["inference"] == pytest.approx(45.0)
    assert got["client_p50"] == pytest.approx(65.0)
    # The overhead is each request's own latency over its own inference: the median of
    # 23/40, 15/45, 15/190, 15/200, 23/42.
    assert got["ovh"] == pytest.approx(15.0 / 45.0 * 100.0)

"""Placement: balanced within one, capped, sticky, and moving only what a join or a leave needs."""

from __future__ import annotations

from collections import Counter

from hypothesis import given, settings
from hypothesis import strategies as st

from app.fleet.placement import Rules, plan, target


def _cams(n: int) -> list[str]:
    return [f"cam-{i:03d}" for i in range(n)]


def _settle(
    cams: list[str], members: dict[str, float], holders: dict[str, str | None], rules: Rules
) -> tuple[dict[str, str | None], int]:
    """Apply rounds of the plan until nothing changes: (final holders, rounds taken)."""
    current = dict(holders)
    for rounds in range(1, 500):
        nxt = plan(cams, members, current, rules)
        if nxt == current:
            return current, rounds
        current = dict(nxt)
    raise AssertionError("the plan never settles: it flaps")


def _loads(assign: dict[str, str | None], members: dict[str, float]) -> Counter[str]:
    loads = Counter({r: 0 for r in members})
    loads.update(r for r in assign.values() if r is not None)
    return loads


SETTLED = 1e6


@settings(max_examples=60, deadline=None)
@given(n=st.integers(0, 60), r=st.integers(1, 7), cap=st.one_of(st.none(), st.integers(1, 20)))
def test_cameras_are_spread_within_one_of_the_fair_share_under_the_cap(
    n: int, r: int, cap: int | None
) -> None:
    cams = _cams(n)
    members = {f"rep-{i}": SETTLED for i in range(r)}
    final, _ = _settle(cams, members, {}, Rules(cap=cap, max_moves=3))
    loads = _loads(final, members)
    limit = cap if cap is not None else n
    assert max(loads.values()) <= limit
    owned = sum(loads.values())
    assert owned == min(n, limit * r), "a camera is left unowned while a replica has room"
    if cap is None or n <= cap * r:
        fair = n / r
        assert all(abs(v - fair) < 1 for v in loads.values()), (loads, fair)


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 60), r=st.integers(2, 7), gone=st.integers(0, 6))
def test_a_leaving_replica_moves_only_its_own_cameras(n: int, r: int, gone: int) -> None:
    cams = _cams(n)
    members = {f"rep-{i}": SETTLED for i in range(r)}
    before, _ = _settle(cams, members, {}, Rules(max_moves=3))
    left = f"rep-{gone % r}"
    rest = {k: v for k, v in members.items() if k != left}
    after = plan(cams, rest, before, Rules(max_moves=3))
    moved = {c for c in cams if after[c] != before[c]}
    assert moved == {c for c in cams if before[c] == left}
    assert all(after[c] in rest for c in cams)
    # and the next rounds move nothing more
    assert _settle(cams, rest, after, Rules(max_moves=3))[0] == after


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 60), r=st.integers(1, 6))
def test_a_joining_replica_takes_its_share_from_the_others_and_nothing_else_moves(
    n: int, r: int
) -> None:
    cams = _cams(n)
    members = {f"rep-{i}": SETTLED for i in range(r)}
    before, _ = _settle(cams, members, {}, Rules(max_moves=3))
    joined = {**members, "rep-new": SETTLED}
    after, _ = _settle(cams, joined, before, Rules(max_moves=3))
    moved = {c for c in cams if after[c] != before[c]}
    assert all(after[c] == "rep-new" for c in moved), "a camera moved between old replicas"
    assert len(moved) == n // (r + 1) or len(moved) == -(-n // (r + 1))


def test_a_joining_replica_waits_for_its_hold_off_then_takes_a_few_at_a_time() -> None:
    cams = _cams(30)
    rules = Rules(hold_off_s=20.0, max_moves=2)
    old = {"a": SETTLED, "b": SETTLED}
    before, _ = _settle(cams, old, {}, rules)
    # During the hold-off the newcomer gets nothing: every camera has a holder with room.
    early = plan(cams, {**old, "c": 5.0}, before, rules)
    assert early == before
    # After it, each round moves at most two cameras, until c has its third.
    members = {**old, "c": 25.0}
    current = dict(before)
    rounds = 0
    while True:
        nxt = plan(cams, members, current, rules)
        changed = sum(nxt[c] != current[c] for c in cams)
        assert changed <= 2
        if changed == 0:
            break
        current, rounds = nxt, rounds + 1
    assert Counter(current.values())["c"] == 10
    assert rounds == 5


def test_a_joining_replica_takes_orphans_at_once_when_the_others_are_full() -> None:
    cams = _cams(6)
    rules = Rules(cap=2, hold_off_s=20.0)
    got = target(cams, {"a": SETTLED, "b": SETTLED, "c": 1.0}, {}, rules)
    assert Counter(got.values()) == {"a": 2, "b": 2, "c": 2}


def test_a_replica_over_its_cap_sheds_the_excess_in_one_round() -> None:
    cams = _cams(10)
    holders: dict[str, str | None] = dict.fromkeys(cams, "a")
    got = plan(cams, {"a": SETTLED, "b": SETTLED}, holders, Rules(cap=4, max_moves=1))
    counts = Counter(got.values())
    assert counts["a"] <= 4
    # with every replica full, the rest waits unowned rather than overload one
    assert counts[None] == 2 and counts["b"] == 4


def test_a_cold_fleet_with_no_settled_replica_places_everything() -> None:
    cams = _cams(9)
    got = plan(cams, {"a": 0.1, "b": 0.2, "c": 0.3}, {}, Rules(hold_off_s=30))
    assert Counter(got.values()) == {"a": 3, "b": 3, "c": 3}


def test_the_plan_is_the_same_whatever_order_the_inputs_come_in() -> None:
    cams = _cams(25)
    members = {"x": SETTLED, "y": SETTLED, "z": 3.0}
    holders: dict[str, str | None] = {c: ("x" if i % 3 else "y") for i, c in enumerate(cams)}
    a = plan(cams, members, holders, Rules())
    b = plan(list(reversed(cams)), dict(reversed(members.items())), holders, Rules())
    assert a == b

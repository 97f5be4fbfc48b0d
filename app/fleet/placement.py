"""Which replica should own which camera: pure functions, the same answer on every replica.

Every replica computes the plan from the same inputs (the cameras, the live members with
their join ages, the current lease holders) and acts only on its own part of it: it acquires
the free cameras planned for it and releases the ones planned elsewhere.

The rules:

- **Sticky.** A camera stays with its live holder while that holder is within its quota.
- **Balanced, capped.** Quotas split the cameras over the settled replicas to within one of
  each other, none above ``cap`` (``MOHE_MAX_CAMERAS``); the replicas holding more get the
  larger quotas, so a join or a leave moves no camera between the replicas that stay.
- **Rendezvous.** A camera without a holder goes to the replica that ranks it highest by
  rendezvous (highest-random-weight) hashing among those with room.
- **Hold-off.** A replica that joined less than ``hold_off_s`` ago is not yet counted in the
  quotas: it takes only cameras nobody else has room for.
- **Few at a time.** At most ``max_moves`` cameras leave a live holder per round (except what
  a replica holds above its cap), chosen the same way on every replica, so a join fills its
  share gradually, and once balanced nothing moves: no flapping.
"""

from __future__ import annotations

import hashlib
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass


@dataclass(frozen=True)
class Rules:
    """How cameras are spread; the same on every replica."""

    cap: int | None = None
    hold_off_s: float = 20.0
    max_moves: int = 2

    def __post_init__(self) -> None:
        if self.cap is not None and self.cap < 1:
            raise ValueError(f"cap must be at least 1 (or None), got {self.cap}")
        if self.hold_off_s < 0:
            raise ValueError(f"hold_off_s must not be negative, got {self.hold_off_s}")
        if self.max_moves < 1:
            raise ValueError(f"max_moves must be at least 1, got {self.max_moves}")


def weight(camera: str, replica: str) -> int:
    """The rendezvous weight of ``replica`` for ``camera`` (a stable 64-bit hash)."""
    digest = hashlib.blake2b(f"{camera}\x00{replica}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big")


def preference(camera: str, replicas: Iterable[str]) -> list[str]:
    """The replicas in the order ``camera`` prefers them (highest weight first)."""
    return sorted(replicas, key=lambda r: (-weight(camera, r), r))


def quotas(
    n_cameras: int, replicas: Iterable[str], held: Mapping[str, int], cap: int | None
) -> dict[str, int]:
    """How many cameras each replica should own: within one of each other, at most ``cap``;
    the extra ones go to the replicas that hold the most now (ties by hash)."""
    order = sorted(replicas, key=lambda r: (-held.get(r, 0), weight("", r), r))
    if not order:
        return {}
    limit = cap if cap is not None else n_cameras
    assignable = min(n_cameras, limit * len(order))
    base, extra = divmod(assignable, len(order))
    return {r: min(limit, base + (1 if i < extra else 0)) for i, r in enumerate(order)}


def target(
    cameras: Iterable[str],
    members: Mapping[str, float],
    holders: Mapping[str, str | None],
    rules: Rules,
) -> dict[str, str | None]:
    """The balanced assignment the fleet converges to (no move limit): camera → replica, or
    None when every live replica is at its cap."""
    cams = sorted(set(cameras))
    live = set(members)
    if not live:
        return dict.fromkeys(cams)
    cur = {c: h for c in cams if (h := holders.get(c)) is not None and h in live}
    settled = {r for r, age in members.items() if age >= rules.hold_off_s} or live
    joining = live - settled
    limit = rules.cap if rules.cap is not None else len(cams)
    held = Counter(cur.values())

    # A joining replica keeps what it already holds (orphans it took during its hold-off).
    quota = {r: min(limit, held.get(r, 0)) for r in joining}
    quota.update(quotas(len(cams) - sum(quota.values()), settled, held, rules.cap))

    out: dict[str, str | None] = {}
    load: Counter[str] = Counter()
    for r in sorted(live):
        mine = sorted((c for c in cams if cur.get(c) == r), key=lambda c: (-weight(c, r), c))
        for c in mine[: quota[r]]:
            out[c] = r
            load[r] += 1
    free = [c for c in cams if c not in out]
    for c in free:
        for r in preference(c, settled):
            if load[r] < quota[r]:
                out[c] = r
                load[r] += 1
                break
    # What the settled replicas cannot take goes to any live replica with room under its cap.
    for c in free:
        if c in out:
            continue
        out[c] = None
        for r in preference(c, live):
            if load[r] < limit:
                out[c] = r
                load[r] += 1
                break
    return out


def plan(
    cameras: Iterable[str],
    members: Mapping[str, float],
    holders: Mapping[str, str | None],
    rules: Rules,
) -> dict[str, str | None]:
    """This round's assignment: the :func:`target`, with at most ``rules.max_moves`` cameras
    taken from a live holder (plus whatever a holder has above its cap). Free cameras always
    get their target at once."""
    cams = sorted(set(cameras))
    full = target(cams, members, holders, rules)
    live = set(members)
    cur = {c: h for c in cams if (h := holders.get(c)) is not None and h in live}
    moves = [c for c in cams if c in cur and full[c] != cur[c]]
    allowed: set[str] = set()
    if rules.cap is not None:
        held = Counter(cur.values())
        for r, n in held.items():
            if n > rules.cap:
                theirs = sorted((c for c in moves if cur[c] == r), key=lambda c: weight(c, "~"))
                allowed.update(theirs[: n - rules.cap])
    rest = sorted((c for c in moves if c not in allowed), key=lambda c: (weight(c, "~"), c))
    allowed.update(rest[: rules.max_moves])
    return {c: (cur[c] if c in cur and c not in allowed else full[c]) for c in cams}


def mine(assignment: Mapping[str, str | None], replica: str) -> set[str]:
    """The cameras an assignment gives ``replica``."""
    return {c for c, r in assignment.items() if r == replica}

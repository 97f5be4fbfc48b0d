"""SIGHUP from the moment `mohe serve` starts, until the service's reload handler takes over.

By default a hangup ends a process. The service reloads its cameras on SIGHUP, but it can
install that handler only once its event loop runs, after the heavy imports and the model
load; a ``kill -HUP`` sent in that window (a deploy script, ``systemctl reload``) would kill
it. `hold_hangups` catches SIGHUP first thing instead and remembers it; the service asks
`take_hangup` once it is ready and reloads then, so such a hangup is applied, not lost.
"""

from __future__ import annotations

import signal
import threading
from types import FrameType

_state = {"held": False, "pending": False}


def _remember(signum: int, frame: FrameType | None) -> None:
    _state["pending"] = True  # a plain store: safe whatever the main thread was doing


def hold_hangups() -> bool:
    """Catch SIGHUP from now on and remember it; False where that is impossible (no
    SIGHUP on this platform, or not the main thread)."""
    hup = getattr(signal, "SIGHUP", None)
    if hup is None or threading.current_thread() is not threading.main_thread():
        return False
    signal.signal(hup, _remember)
    _state["held"] = True
    return True


def holding_hangups() -> bool:
    """True once `hold_hangups` has caught SIGHUP in this process."""
    return _state["held"]


def take_hangup() -> bool:
    """True when a SIGHUP arrived since hangups were held (or since the last call)."""
    pending, _state["pending"] = _state["pending"], False
    return pending

"""Giving memory back to the OS after peaks (glibc).

A 50 MP decode or a large stream message leaves freed chunks inside glibc's heaps and
per-thread arenas, and often buffers held only by reference cycles (exception tracebacks);
without a collection and ``malloc_trim`` the RSS stays at the peak. Code that did large work
calls `note_peak`; the process's `TRIMMER` (run by the app's lifespan) collects and trims at
most once per tick, only after such a note, so ordinary traffic never pays for a collection.
Memory pools of their own (a model runtime's arena) register with `Trimmer.on_trim` and are
emptied before each trim. Outside glibc (musl, macOS) trimming is a no-op.
"""

from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import gc
import logging
import threading
import weakref
from collections.abc import Callable

log = logging.getLogger("mohe")

#: mallopt parameter numbers from glibc's malloc.h.
_M_ARENA_MAX = -8


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        lib = ctypes.CDLL(name)
        lib.malloc_trim  # noqa: B018 - glibc only: probe the symbol
        lib.mallopt  # noqa: B018
    except (OSError, AttributeError):
        return None
    return lib


_LIBC = _libc()


def malloc_trim() -> bool:
    """Return free heap pages of every arena to the OS; True when glibc released any."""
    if _LIBC is None:
        return False
    return bool(_LIBC.malloc_trim(0))


def limit_arenas(count: int) -> bool:
    """Cap glibc's malloc arenas (like MALLOC_ARENA_MAX): fewer arenas, less memory kept
    per decode thread. Returns False where unsupported."""
    if _LIBC is None:
        return False
    return bool(_LIBC.mallopt(_M_ARENA_MAX, int(count)))


class Trimmer:
    """Trims after peaks, off the hot path: requests call ``note_peak`` after a large frame
    or message; ``run`` (a background task) trims once per ``interval_s`` when one was noted.
    """

    def __init__(self, *, enabled: bool = True, interval_s: float = 2.0) -> None:
        self.supported = _LIBC is not None
        self.enabled = enabled and self.supported
        self.interval_s = interval_s
        self.trims = 0
        self._dirty = False
        self._pools: list[weakref.WeakMethod[Callable[[], object]]] = []
        self._pools_lock = threading.Lock()

    def on_trim(self, give_back: Callable[[], object]) -> None:
        """Call ``give_back`` (a bound method, held weakly: its object may go) before each
        trim: a pool of its own that kept the peak's memory hands it to the C heap."""
        with self._pools_lock:
            self._pools = [ref for ref in self._pools if ref() is not None]
            self._pools.append(weakref.WeakMethod(give_back))

    def give_back_pools(self) -> None:
        """Empty every registered pool now (the ones whose objects are gone are dropped)."""
        with self._pools_lock:
            self._pools = [ref for ref in self._pools if ref() is not None]
            pools = list(self._pools)
        for ref in pools:
            give_back = ref()
            if give_back is None:
                continue
            try:
                give_back()
            except Exception:  # a pool that cannot shrink must not stop the trim
                log.warning("giving memory back after a peak failed", exc_info=True)

    def note_peak(self) -> None:
        """Something large was freed (or is about to be): trim at the next tick."""
        self._dirty = True

    def trim_if_noted(self) -> bool:
        """Trim now if a peak was noted since the last trim; True when it trimmed."""
        if not (self.enabled and self._dirty):
            return False
        self._dirty = False
        self.trims += 1
        self.give_back_pools()
        # Buffers of a closed connection or a failed frame often sit in reference cycles
        # (an exception's traceback and its frames): measured, a 19 MB message flood kept
        # +170 MB through malloc_trim alone and went back below its start after a collection.
        gc.collect()
        malloc_trim()
        return True

    async def run(self) -> None:
        """Forever: every ``interval_s``, trim in a worker thread if a peak was noted."""
        while self.enabled:
            await asyncio.sleep(self.interval_s)
            if self._dirty:
                await asyncio.to_thread(self.trim_if_noted)


#: One per process: what it trims (the C heap) is the process's.
TRIMMER = Trimmer()
#: Frames at least this large (decoded pixels) note a peak: 4 MP is 12 MB of BGR.
PEAK_FRAME_PX = 4_000_000


def note_peak() -> None:
    """Ask the process's trimmer to trim at its next tick (cheap; call after large work)."""
    TRIMMER.note_peak()

"""What bounds the work in flight: decoded pixels, and threads that outlive their caller.

``run_to_completion`` runs blocking work in a thread and, when the awaiting task is
cancelled (a client that disconnects mid-decode), waits for the thread before letting the
cancellation through, so an admission slot is never released while its pixels still exist.
``PixelBudget`` bounds the decoded pixels of all frames in flight.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Callable
from concurrent.futures import Executor
from typing import TypeVar

T = TypeVar("T")


async def run_to_completion(executor: Executor | None, fn: Callable[[], T]) -> T:
    """``fn()`` on ``executor`` (None: the loop's default pool); a cancellation of the caller
    is delivered only once ``fn`` has returned, so resources the caller holds for it (an
    admission slot, a frame buffer) outlive the thread that uses them."""
    return await outlive_cancellation(asyncio.get_running_loop().run_in_executor(executor, fn))


async def outlive_cancellation(
    future: asyncio.Future[T], on_cancel: Callable[[], None] | None = None
) -> T:
    """``future``'s result; a cancellation of the caller calls ``on_cancel`` (to ask the
    work to stop early) and is delivered only once ``future`` is done, its outcome then
    retrieved (the caller is gone, nobody else will look at it)."""
    try:
        return await asyncio.shield(future)
    except asyncio.CancelledError:
        if on_cancel is not None:
            on_cancel()
        while not future.done():
            with contextlib.suppress(BaseException):
                await asyncio.shield(future)
        if not future.cancelled():
            future.exception()
        raise


class PixelBudget:
    """Decoded pixels in flight, at most ``capacity``: with MOHE_MAX_PIXELS as capacity a
    50 MP frame is decoded alone, while ordinary frames are limited by the frame count only.
    A frame's pixels count from before its decode until its result is built. Waiters are
    served in arrival order, so a stream of small frames cannot starve a large one."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.used = 0
        self._changed = asyncio.Event()
        self._turn = asyncio.Lock()

    @contextlib.asynccontextmanager
    async def hold(self, pixels: int) -> AsyncIterator[None]:
        """Wait until ``pixels`` fit (a frame over the capacity waits for an empty budget)."""
        pixels = min(pixels, self.capacity)
        async with self._turn:  # first come, first served: small frames never overtake
            while self.used + pixels > self.capacity:
                self._changed.clear()
                await self._changed.wait()
            self.used += pixels
        try:
            yield
        finally:
            self.used -= pixels
            self._changed.set()

"""A frame's stages across threads, handed from thread to thread without the event loop.

A planned frame is a generator of hops (`app.pipeline.frame_service`): each yields
(executor, work) and is sent the work's result. `drive` runs them so that the event loop
hands the frame off once and is handed its result once: each thread that ends a hop
advances the stages itself and gives the next hop straight to its executor, or runs it
right away when it belongs to the executor that thread serves. Going back to the loop
between hops costs a wake-up of the loop, a callback and a new submission per hop; on two
busy cores that was about a fifth of a millisecond to two milliseconds a hop.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import Callable, Generator
from concurrent.futures import Executor
from typing import Any, TypeVar

from app.core.inflight import outlive_cancellation

T = TypeVar("T")

#: One hop of a frame's stages: the executor it runs on and the work.
Hop = tuple[Executor, Callable[[], Any]]


class _Chain:
    """The stages of one frame in flight: advanced by whichever thread ends a hop."""

    def __init__(
        self, stages: Generator[Hop, Any, Any], loop: asyncio.AbstractEventLoop,
        done: asyncio.Future[Any],
    ) -> None:
        self.stages = stages
        self.loop = loop
        self.done = done
        #: Set by a cancelled caller: the stages stop at the next hop.
        self.stop = threading.Event()

    def start(self) -> None:
        """On the loop: the stages up to their first hop, which goes to its executor."""
        self._advance(None, None)

    def _run(self, executor: Executor, work: Callable[[], Any]) -> None:
        """On a thread of ``executor``: one hop, then on to the next."""
        try:
            value = work()
        except BaseException as exc:
            self._fail(exc)
            return
        self._advance(value, executor)

    def _advance(self, value: Any, here: Executor | None) -> None:
        """Send ``value`` into the stages and run their hops on this thread while they
        belong to ``here`` (the executor this thread serves; None: the loop's thread);
        the first hop of another executor is submitted to it."""
        try:
            while True:
                if self.stop.is_set():
                    self.stages.close()
                    self._settle(None, None, cancelled=True)
                    return
                executor, work = self.stages.send(value)
                if executor is not here:
                    executor.submit(self._run, executor, work)
                    return
                try:
                    value = work()
                except BaseException as exc:  # a hop's own StopIteration too
                    self._fail(exc)
                    return
        except StopIteration as end:
            self._settle(end.value, None)
        except BaseException as exc:
            self._fail(exc)

    def _fail(self, exc: BaseException) -> None:
        with contextlib.suppress(BaseException):
            self.stages.close()
        if isinstance(exc, StopIteration):  # a future cannot hold one
            error = RuntimeError(f"a stage raised StopIteration: {exc!r}")
            error.__cause__ = exc
            exc = error
        self._settle(None, exc)

    def _settle(self, value: Any, exc: BaseException | None, *, cancelled: bool = False) -> None:
        """Hand the outcome to the loop: the one hand-off back."""
        done = self.done

        def settle() -> None:
            if done.done():
                return
            if cancelled:
                done.cancel()
            elif exc is not None:
                done.set_exception(exc)
            else:
                done.set_result(value)

        with contextlib.suppress(RuntimeError):  # a closed loop: nobody waits any more
            self.loop.call_soon_threadsafe(settle)


async def drive(stages: Generator[Hop, Any, T]) -> T:
    """The stages' result, their hops run on their executors (see the module docstring).

    A cancellation of the caller stops the stages at their next hop (``GeneratorExit`` at
    the ``yield``, as ``close`` does) and is delivered only once no thread runs them any
    more, so what the caller holds for the frame (an admission slot, the pixel budget)
    outlives every thread that uses it. An exception of a hop closes the stages and is
    raised here."""
    loop = asyncio.get_running_loop()
    done: asyncio.Future[T] = loop.create_future()
    chain = _Chain(stages, loop, done)
    chain.start()
    return await outlive_cancellation(done, chain.stop.set)

"""A small text progress bar on stderr (no dependency)."""

from __future__ import annotations

import sys
import time
from types import TracebackType
from typing import TextIO


class ProgressBar:
    """``[#####-----]  12/40 frames`` redrawn in place; a plain counter when the total is
    unknown. Draws at most every 0.1 s, and only when ``enabled``."""

    def __init__(
        self,
        total: int | None,
        label: str,
        *,
        enabled: bool = True,
        stream: TextIO | None = None,
        width: int = 30,
    ) -> None:
        self.total = total if total and total > 0 else None
        self.label = label
        self.enabled = enabled
        self.stream = stream if stream is not None else sys.stderr
        self.width = width
        self.count = 0
        self._last_draw = 0.0

    def update(self, n: int = 1) -> None:
        """Advance by ``n`` items."""
        self.count += n
        now = time.monotonic()
        if self.enabled and (now - self._last_draw >= 0.1 or self.count == self.total):
            self._last_draw = now
            self._draw()

    def _draw(self) -> None:
        if self.total is None:
            text = f"{self.count} {self.label}"
        else:
            done = min(self.count, self.total)
            filled = round(self.width * done / self.total)
            bar = "#" * filled + "-" * (self.width - filled)
            text = f"[{bar}] {done:>{len(str(self.total))}}/{self.total} {self.label}"
        self.stream.write("\r" + text)
        self.stream.flush()

    def close(self) -> None:
        """Draw the final state and end the line."""
        if self.enabled:
            self._draw()
            self.stream.write("\n")
            self.stream.flush()

    def __enter__(self) -> ProgressBar:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

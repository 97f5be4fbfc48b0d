"""Progress bars for the long calibration commands: tqdm on stderr, only on a terminal.

A bar redraws its line with carriage returns; in a redirected log that is a file full of
``\r`` copies, so the bar is off whenever its stream is not a terminal (and with
``enabled=False``, the commands' ``--quiet``).
"""

from __future__ import annotations

import sys
from typing import TextIO

from tqdm import tqdm


def progress_bar(
    total: int | None, unit: str, *, enabled: bool = True, stream: TextIO | None = None
) -> tqdm[None]:
    """A tqdm bar counting ``unit`` up to ``total`` (None: a plain counter); use
    ``bar.update()`` per item and close it (or use it as a context manager)."""
    out = stream if stream is not None else sys.stderr
    on = enabled and bool(getattr(out, "isatty", lambda: False)())
    return tqdm(total=total, unit=f" {unit}", file=out, disable=not on, dynamic_ncols=True,
                leave=True)

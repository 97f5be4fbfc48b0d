"""What the browser tests share: the API key they set and a watched page."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from support import REPO

KEY = "browser-test-key-0123456789"
SHOTS = REPO / "test-output" / "screenshots"
DOCS_SHOTS = REPO / "docs" / "screenshots"


@dataclass
class Watched:
    """A page with what it did: console errors, uncaught exceptions, every request and
    WebSocket URL."""

    page: Any
    base: str
    errors: list[str] = field(default_factory=list)
    requests: list[str] = field(default_factory=list)
    sockets: list[str] = field(default_factory=list)

    def foreign_requests(self) -> list[str]:
        """Requests to any host but the server (data: and blob: URLs stay in the page)."""
        own = urlsplit(self.base).netloc
        return [u for u in self.requests + self.sockets
                if urlsplit(u).scheme not in ("data", "blob") and urlsplit(u).netloc != own]

    def wait_polls(self, path: str, count: int = 2, timeout_ms: float = 15_000) -> list[int]:
        """The statuses of the page's next ``count`` answers from ``path`` (its polls),
        however long they take to come."""
        statuses = []
        for _ in range(count):
            with self.page.expect_response(lambda r: urlsplit(r.url).path == path,
                                           timeout=timeout_ms) as answer:
                pass
            statuses.append(int(answer.value.status))
        return statuses

    def screenshot(self, name: str, *, docs: bool = True) -> Path:
        """Save a PNG in test-output/screenshots (and, for a README picture (``docs``),
        its JPEG in docs/screenshots when asked)."""
        SHOTS.mkdir(parents=True, exist_ok=True)
        path = SHOTS / f"{name}.png"
        self.page.screenshot(path=str(path))
        if docs and os.environ.get("MOHE_DOCS_SCREENSHOTS"):
            DOCS_SHOTS.mkdir(parents=True, exist_ok=True)
            self.page.screenshot(path=str(DOCS_SHOTS / f"{name}.jpg"), type="jpeg", quality=70)
        return path

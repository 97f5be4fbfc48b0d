"""Source URLs: their kind, and passwords never shown."""

from __future__ import annotations

import pytest

from app.sources.url import mask_url, source_kind


@pytest.mark.parametrize(("url", "shown"), [
    ("rtsp://admin:s3cret@10.0.0.5:554/stream1", "rtsp://admin:***@10.0.0.5:554/stream1"),
    ("http://viewer:p%40ss@cam.local/video.mjpg", "http://viewer:***@cam.local/video.mjpg"),
    ("rtsp://admin@10.0.0.5/stream1", "rtsp://admin@10.0.0.5/stream1"),
    ("http://cam.local/snap.cgi?user=ops&pwd=hunter2&res=hd",
     "http://cam.local/snap.cgi?user=ops&pwd=***&res=hd"),
    ("rtsp://10.0.0.5/stream1", "rtsp://10.0.0.5/stream1"),
    ("/videos/lobby.mp4", "/videos/lobby.mp4"),
])
def test_password_is_masked(url: str, shown: str) -> None:
    assert mask_url(url) == shown
    for secret in ("s3cret", "p%40ss", "hunter2"):
        assert secret not in mask_url(url)


@pytest.mark.parametrize(("url", "kind"), [
    ("rtsp://h/s", "rtsp"), ("RTSPS://h/s", "rtsp"), ("http://h/v.mjpg", "http"),
    ("https://h/v.mp4", "http"), ("clip.mp4", "file"), ("file:///data/clip.mp4", "file"),
])
def test_kinds(url: str, kind: str) -> None:
    assert source_kind(url) == kind


def test_unsupported_scheme_is_named() -> None:
    with pytest.raises(ValueError, match="unsupported source scheme 'ftp'"):
        source_kind("ftp://h/clip.mp4")

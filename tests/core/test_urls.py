"""Source URLs: their kind, and passwords never shown."""

from __future__ import annotations

import pytest

from app.core.redact import is_secret_name
from app.core.urls import mask_text, mask_url, source_kind


@pytest.mark.parametrize(("url", "shown"), [
    ("rtsp://admin:s3cret@10.0.0.5:554/stream1", "rtsp://admin:***@10.0.0.5:554/stream1"),
    ("http://viewer:p%40ss@cam.local/video.mjpg", "http://viewer:***@cam.local/video.mjpg"),
    ("rtsp://admin@10.0.0.5/stream1", "rtsp://***@10.0.0.5/stream1"),
    ("https://ghp_TOKEN7@cam.example/live.m3u8", "https://***@cam.example/live.m3u8"),
    ("http://cam/x?psw=S1&api_key=S2&access_token=S3&apikey=S4&secret=S5&res=hd",
     "http://cam/x?psw=***&api_key=***&access_token=***&apikey=***&secret=***&res=hd"),
    ("rtsp://cam/stream;user=ops;password=S6;channel=1",
     "rtsp://cam/stream;user=ops;password=***;channel=1"),
    ("https://b.s3.example/v.mp4?X-Amz-Credential=S7&X-Amz-Signature=S8&X-Amz-Expires=60",
     "https://b.s3.example/v.mp4?X-Amz-Credential=***&X-Amz-Signature=***&X-Amz-Expires=60"),
    ("http://cam/v.cgi?AuthToken=S9&Session-Id=S10#frag",
     "http://cam/v.cgi?AuthToken=***&Session-Id=***#frag"),
    ("http://cam.local/snap.cgi?user=ops&pwd=hunter2&res=hd",
     "http://cam.local/snap.cgi?user=ops&pwd=***&res=hd"),
    ("rtsp://10.0.0.5/stream1", "rtsp://10.0.0.5/stream1"),
    ("rtsp://admin:hunter2/x@10.0.0.5/s", "rtsp://admin:***@10.0.0.5/s"),
    ("rtsp://admin:hunter2@x@[fe80::1]:554/s", "rtsp://admin:***@[fe80::1]:554/s"),
    ("/videos/lobby.mp4", "/videos/lobby.mp4"),
])
def test_password_is_masked(url: str, shown: str) -> None:
    assert mask_url(url) == shown
    for secret in ("s3cret", "p%40ss", "hunter2", "TOKEN7", *(f"S{i}=" for i in range(11)),
                   *(f"S{i}&" for i in range(11))):
        assert secret not in mask_url(url)


def test_urls_inside_a_message_are_masked() -> None:
    text = ("source.url: cannot open 'rtsp://admin:s3cret@cam/s;password=S6' (after "
            "http://cam/x?api_key=S2)")
    assert mask_text(text) == ("source.url: cannot open 'rtsp://admin:***@cam/s;password=***' "
                               "(after http://cam/x?api_key=***)")


@pytest.mark.parametrize(("url", "kind"), [
    ("rtsp://h/s", "rtsp"), ("RTSPS://h/s", "rtsp"), ("http://h/v.mjpg", "http"),
    ("https://h/v.mp4", "http"), ("clip.mp4", "file"), ("file:///data/clip.mp4", "file"),
])
def test_kinds(url: str, kind: str) -> None:
    assert source_kind(url) == kind


def test_unsupported_scheme_is_named() -> None:
    with pytest.raises(ValueError, match="unsupported source scheme 'ftp'"):
        source_kind("ftp://h/clip.mp4")


@pytest.mark.parametrize(("name", "secret"), [
    ("psw", True), ("API_KEY", True), ("x-amz-signature", True), ("AuthToken", True),
    ("sessionid", True), ("ticket", True), ("sigma_px", False), ("res", False),
    ("channel", False), ("fps", False),
])
def test_secret_names(name: str, secret: bool) -> None:
    assert is_secret_name(name) is secret

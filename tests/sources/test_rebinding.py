"""A source's host name is resolved once per open and every connection goes to the address
that was checked: a name re-pointed between the check and the decoder's connection (DNS
rebinding) never reaches the new address, and with MOHE_SOURCE_HOSTS set a listed name
that resolves to a loopback, link-local or other special address is refused. The resolver
is injected (no real DNS); real MJPEG and RTSP cameras on loopback, real decoders."""

from __future__ import annotations

import contextlib
import socket
import threading
from collections.abc import Iterator

import cv2
import numpy as np
import pytest
from mjpeg import MjpegServer
from rtsphost import RtspHost
from support import free_port

from app.sources.capture import open_capture
from app.sources.policy import (
    CANNOT_OPEN,
    HostRule,
    SourcePolicy,
    SourceUnavailable,
    special_address,
)

TRAP = "127.0.0.2"  # where the name is re-pointed: a listener that counts who came


class Rebinding:
    """Answers ``first`` for the first question about a name, ``then`` for every later one."""

    def __init__(self, first: str, then: str) -> None:
        self.first, self.then = first, then
        self.asked: list[str] = []

    def __call__(self, host: str, port: int) -> list[str]:
        self.asked.append(host)
        return [self.first if len(self.asked) == 1 else self.then]


@contextlib.contextmanager
def trap(port: int) -> Iterator[list[int]]:
    """A listener on `TRAP`:``port``; yields the list of connections it accepted."""
    came: list[int] = []
    listener = socket.create_server((TRAP, port))

    def accept() -> None:
        while True:
            try:
                conn, _ = listener.accept()
            except OSError:
                return
            came.append(1)
            conn.close()

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    try:
        yield came
    finally:
        with contextlib.suppress(OSError):
            listener.shutdown(socket.SHUT_RDWR)
        listener.close()
        thread.join(timeout=5)


@pytest.fixture(scope="module")
def jpeg() -> bytes:
    image = np.full((240, 320, 3), 60, np.uint8)
    cv2.rectangle(image, (40, 40), (200, 200), (0, 200, 255), -1)
    return cv2.imencode(".jpg", image)[1].tobytes()


def _read(url: str, policy: SourcePolicy) -> tuple[int, int]:
    capture = open_capture(url, policy=policy, timeout_s=3)
    try:
        for _ in range(3):
            assert capture.grab() is not None
        height, width = capture.retrieve().shape[:2]
        return width, height
    finally:
        capture.release()


def test_an_http_source_re_pointed_after_its_check_is_read_from_the_checked_address(
    jpeg: bytes,
) -> None:
    """The check's request and the decoder's (through the egress proxy) both go to the
    first answer; the name is asked once."""
    with MjpegServer([jpeg], fps=10) as camera, trap(camera.port) as came:
        resolver = Rebinding("127.0.0.1", TRAP)
        policy = SourcePolicy(egress=True, resolve=resolver)
        assert _read(f"http://cam.test:{camera.port}/stream.mjpg", policy) == (320, 240)
        assert came == []
        assert resolver.asked == ["cam.test"]


def test_an_rtsp_source_re_pointed_after_its_check_is_relayed_to_the_checked_address(
    jpeg: bytes,
) -> None:
    """The preflight's OPTIONS/DESCRIBE and the relayed decoder connection: one address."""
    with RtspHost(jpegs=[jpeg]) as camera, trap(camera.port) as came:
        resolver = Rebinding("127.0.0.1", TRAP)
        policy = SourcePolicy(resolve=resolver)
        assert _read(f"rtsp://cam.test:{camera.port}/live", policy) == (320, 240)
        assert camera.connections == 2  # the check and the decoder
        assert came == []
        assert resolver.asked == ["cam.test"]


@pytest.mark.parametrize("scheme", ["http", "rtsp"])
def test_a_name_with_an_address_that_does_not_answer_is_reached_at_the_next_one(
    scheme: str, jpeg: bytes
) -> None:
    """Of the addresses a name resolves to, the first that answers the check's connection
    is the one the decoder's connections go to."""
    with (MjpegServer([jpeg], fps=10) if scheme == "http" else RtspHost(jpegs=[jpeg])) as cam:
        path = "/stream.mjpg" if scheme == "http" else "/live"
        policy = SourcePolicy(egress=True, resolve=lambda host, port: ["127.0.0.5", "127.0.0.1"])
        assert _read(f"{scheme}://cam.test:{cam.port}{path}", policy) == (320, 240)


@pytest.mark.parametrize("scheme", ["http", "rtsp"])
@pytest.mark.parametrize("answer", [TRAP, "169.254.169.254", "::1", "::ffff:127.0.0.2",
                                    "0.0.0.0"])
def test_a_listed_name_resolving_to_a_special_address_is_refused(
    scheme: str, answer: str
) -> None:
    policy = SourcePolicy(hosts=(HostRule.parse("cam.test"),), egress=True,
                          resolve=lambda host, port: [answer])
    port = free_port()
    with trap(port) as came, pytest.raises(SourceUnavailable) as refused:
        open_capture(f"{scheme}://cam.test:{port}/live", policy=policy, timeout_s=2)
    assert str(refused.value) == CANNOT_OPEN
    assert came == []


def test_which_addresses_a_name_may_resolve_to() -> None:
    listed = SourcePolicy(hosts=(HostRule.parse("*.cams.example"), HostRule.parse(TRAP)),
                          resolve=lambda host, port: ["127.0.0.3", "10.0.0.7"])
    assert listed.pin("door.cams.example", 554) == "10.0.0.7"  # the first allowed one
    assert listed.pin("10.0.0.9", 554) == "10.0.0.9"  # an address is its own answer
    only_loopback = SourcePolicy(hosts=listed.hosts, resolve=lambda host, port: [TRAP])
    assert only_loopback.pin("door.cams.example", 554) == TRAP  # listed as an address
    any_host = SourcePolicy(resolve=lambda host, port: ["127.0.0.1"])
    assert any_host.pin("localhost", 80) == "127.0.0.1"  # no list: any host, any address
    failing = SourcePolicy(resolve=lambda host, port: [])
    with pytest.raises(SourceUnavailable, match=CANNOT_OPEN):
        failing.pin("nowhere.test", 80)
    assert [special_address(a) for a in ("10.1.2.3", "192.168.1.20", "8.8.8.8", "fe80::1",
                                         "224.0.0.1", "::ffff:169.254.169.254")] == [
        False, False, False, True, True, True]

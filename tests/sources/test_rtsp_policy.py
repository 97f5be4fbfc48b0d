"""RTSP sources stay on the hosts the policy allows: a redirect to another host is refused
before the decoder opens, a server that redirects only the decoder's own request gets no
connection anywhere else, and every failure looks alike (the same text, no sooner than the
open timeout). Real RTSP cameras on two loopback addresses (tests/rtsphost.py), real
decoders, the real service on uvicorn."""

from __future__ import annotations

import shutil
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import httpx
import numpy as np
import numpy.typing as npt
import pytest
from fastapi import FastAPI
from rtsphost import Answer, RtspHost, redirect
from scenes import scene_profile
from support import free_port, live_server
from webhost import WebHost

from app.camera.profile import SourceOptions
from app.camera.store import save_profile
from app.sources.capture import BACKENDS, Backend, Capture, open_capture
from app.sources.policy import CANNOT_OPEN, HostRule, SourcePolicy, SourceUnavailable
from app.sources.rtsp import _ClientStream, _ServerStream, _Urls
from app.sources.worker import SourceWorker

OTHER_HOST = "127.0.0.2"  # a second loopback address: "another host" for the redirects


@pytest.fixture(scope="module")
def picture() -> npt.NDArray[np.uint8]:
    image = np.full((240, 320, 3), 40, np.uint8)
    cv2.rectangle(image, (60, 40), (220, 200), (0, 180, 255), -1)
    return image


@pytest.fixture(scope="module")
def jpegs(picture: npt.NDArray[np.uint8]) -> list[bytes]:
    return [cv2.imencode(".jpg", picture)[1].tobytes()]


def _frames(capture: Capture, n: int = 3) -> npt.NDArray[np.uint8]:
    try:
        for _ in range(n):
            assert capture.grab() is not None
        return capture.retrieve()
    finally:
        capture.release()


def _same_picture(frame: npt.NDArray[np.uint8], picture: npt.NDArray[np.uint8]) -> bool:
    return frame.shape == picture.shape and float(
        np.abs(frame.astype(np.int16) - picture).mean()) < 3.0


def test_the_service_refuses_an_rtsp_redirect_to_another_host(
    calibrations: Path, app_for: Callable[..., FastAPI], jpegs: list[bytes]
) -> None:
    with RtspHost(OTHER_HOST, jpegs=jpegs) as other, \
            RtspHost(answer=redirect(other.url("/live"))) as cam:
        profile = scene_profile().model_copy(update={
            "id": "door", "source": SourceOptions(url=cam.url("/live"), fps=2).model_dump()})
        save_profile(profile, calibrations / "door.json")
        with live_server(app_for(source_timeout_s=1.0)) as url, \
                httpx.Client(base_url=url, timeout=30) as http:
            deadline = time.monotonic() + 30
            while True:
                source = http.get("/cameras/door").json()["source"]
                if source["state"] == "error":
                    break
                assert time.monotonic() < deadline, source
                time.sleep(0.1)
            assert source["reason"] == CANNOT_OPEN
            assert cam.connections >= 1
        assert other.connections == 0


@pytest.mark.parametrize("status", [301, 302, 303, 305, 307])
def test_a_redirect_to_another_host_is_refused_before_the_decoder_opens(
    status: int, jpegs: list[bytes]
) -> None:
    with RtspHost(OTHER_HOST, jpegs=jpegs) as other, RtspHost(
            answer=lambda n, method, uri: (status, {"Location": other.url("/live")})) as cam:
        with pytest.raises(SourceUnavailable) as failed:
            open_capture(cam.url("/live"), policy=SourcePolicy(), timeout_s=2)
        assert str(failed.value) == CANNOT_OPEN
        assert cam.connections == 1  # the check's own; the decoder never opened
    assert other.connections == 0


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_server_that_redirects_only_the_decoder_sends_it_nowhere(
    backend: Backend, jpegs: list[bytes]
) -> None:
    """The check's connection gets the camera's own answers; every later one (the
    decoder's) a redirect to another host, which the relay cuts."""
    with RtspHost(OTHER_HOST, jpegs=jpegs) as other, \
            RtspHost(jpegs=jpegs, answer=redirect(other.url("/live"), after=1)) as cam:
        with pytest.raises(SourceUnavailable) as failed:
            open_capture(cam.url("/live"), policy=SourcePolicy(), timeout_s=2,
                         backend=backend)
        assert str(failed.value) == CANNOT_OPEN
        assert cam.connections >= 2  # the decoder did connect, through the relay
    assert other.connections == 0


def test_a_udp_transport_is_cut(jpegs: list[bytes]) -> None:
    """A SETUP answered with a UDP transport would send packets where the server says."""
    udp = ("RTP/AVP;unicast;client_port=5000-5001;server_port=6000-6001;"
           f"source={OTHER_HOST}")
    with RtspHost(jpegs=jpegs, answer=lambda n, method, uri: (
            (200, {"Transport": udp, "Session": "1"}) if method == "SETUP" else None)) as cam:
        with pytest.raises(SourceUnavailable, match=CANNOT_OPEN):
            open_capture(cam.url("/live"), policy=SourcePolicy(), timeout_s=2)
        methods = [m for m, _ in cam.requests]
        assert "SETUP" in methods and "PLAY" not in methods


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_redirect_on_the_same_host_is_followed(
    backend: Backend, jpegs: list[bytes], picture: npt.NDArray[np.uint8]
) -> None:
    with RtspHost(jpegs=jpegs) as moved, \
            RtspHost(answer=redirect(moved.url("/moved"))) as cam:
        capture = open_capture(cam.url("/live", "ops:pw"), policy=SourcePolicy(),
                               timeout_s=3, backend=backend)
        assert _same_picture(_frames(capture), picture)
        assert cam.connections == 1  # only the check: the decoder went to the final URL
        assert [m for m, _ in moved.requests].count("DESCRIBE") == 2  # the check, the decoder
    deadline = time.monotonic() + 5
    while any(t.name.startswith("mohe-rtsp-relay") for t in threading.enumerate()):
        assert time.monotonic() < deadline, "the relay outlived its capture"
        time.sleep(0.05)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_camera_that_redirects_only_an_authenticated_request_is_followed(
    backend: Backend, jpegs: list[bytes], picture: npt.NDArray[np.uint8]
) -> None:
    """Digest authentication passes through the relay unchanged, and the check answers the
    challenge itself to see where an authenticated request is sent."""
    def after_login(location: str) -> Answer:
        return lambda n, method, uri: (302, {"Location": location}) if (
            method == "DESCRIBE") else None

    with RtspHost(jpegs=jpegs, digest=("ops", "p@ss")) as moved, RtspHost(
            digest=("ops", "p@ss"), answer=after_login(moved.url("/moved"))) as cam:
        capture = open_capture(cam.url("/live", "ops:p%40ss"), policy=SourcePolicy(),
                               timeout_s=3, backend=backend)
        assert _same_picture(_frames(capture), picture)
        assert cam.connections == 1
        assert "PLAY" in [m for m, _ in moved.requests]
    with RtspHost(OTHER_HOST, jpegs=jpegs) as other, RtspHost(
            digest=("ops", "pw"), answer=after_login(other.url("/live"))) as cam, \
            pytest.raises(SourceUnavailable, match=CANNOT_OPEN):
        open_capture(cam.url("/live", "ops:pw"), policy=SourcePolicy(), timeout_s=3)
    assert other.connections == 0


@pytest.fixture
def tls(tmp_path: Path) -> Path:
    """A self-signed certificate and its key (an rtsps camera's, which nothing verifies)."""
    if shutil.which("openssl") is None:
        pytest.skip("needs the openssl command")
    both = tmp_path / "server.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
                    "-keyout", str(both), "-out", str(tmp_path / "cert.pem"),
                    "-subj", "/CN=camera"], check=True, capture_output=True)
    both.write_bytes((tmp_path / "cert.pem").read_bytes() + both.read_bytes())
    return both


def test_an_rtsps_camera_plays_through_the_relay_and_its_redirects_are_checked(
    tls: Path, jpegs: list[bytes], picture: npt.NDArray[np.uint8]
) -> None:
    with RtspHost(jpegs=jpegs, tls=tls) as cam, RtspHost(OTHER_HOST, tls=tls) as other, \
            RtspHost(answer=redirect(other.url("/live")), tls=tls) as bounce:
        capture = open_capture(cam.url("/live"), policy=SourcePolicy(), timeout_s=3)
        assert _same_picture(_frames(capture), picture)
        assert cam.connections == 2  # the check and the decoder, both over TLS
        with pytest.raises(SourceUnavailable, match=CANNOT_OPEN):
            open_capture(bounce.url("/live"), policy=SourcePolicy(), timeout_s=3)
    assert other.connections == 0


def test_source_hosts_allow_a_redirect_to_a_listed_host(
    jpegs: list[bytes], picture: npt.NDArray[np.uint8]
) -> None:
    with RtspHost(OTHER_HOST, jpegs=jpegs) as other, \
            RtspHost(answer=redirect(other.url("/live"))) as cam:
        listed = SourcePolicy(hosts=(HostRule.parse("127.0.0.1"), HostRule.parse(OTHER_HOST)))
        assert _same_picture(_frames(open_capture(cam.url("/live"), policy=listed,
                                                  timeout_s=3)), picture)
        assert other.connections == 2  # the check and the decoder
        port_only = SourcePolicy(hosts=(HostRule.parse(f"127.0.0.1:{cam.port}"),
                                        HostRule.parse(f"{OTHER_HOST}:{other.port + 1}")))
        with pytest.raises(SourceUnavailable, match=CANNOT_OPEN):
            open_capture(cam.url("/live"), policy=port_only, timeout_s=3)
        assert other.connections == 2


def test_a_redirect_to_another_port_of_a_listed_host_is_refused() -> None:
    """MOHE_SOURCE_HOSTS=host:port holds redirects to that port, even on the same host."""
    with RtspHost() as trap, RtspHost(answer=redirect(trap.url("/x"))) as cam:
        policy = SourcePolicy(hosts=(HostRule.parse(f"127.0.0.1:{cam.port}"),))
        with pytest.raises(SourceUnavailable, match=CANNOT_OPEN):
            open_capture(cam.url("/live"), policy=policy, timeout_s=2)
    assert trap.connections == 0


def test_every_failed_open_looks_alike(jpegs: list[bytes]) -> None:
    """A closed port, a port that speaks another protocol, and a refused redirect: the
    same text, and none reported sooner than the open timeout."""
    timeout_s = 1.5
    policy = SourcePolicy(steady_failures=True)
    with RtspHost(OTHER_HOST, jpegs=jpegs) as other, \
            RtspHost(answer=redirect(other.url("/live"))) as cam, WebHost() as web:
        urls = [f"rtsp://127.0.0.1:{free_port()}/live", f"rtsp://127.0.0.1:{web.port}/live",
                cam.url("/live"), f"http://127.0.0.1:{free_port()}/x.mjpg"]
        answers, took = set(), []
        for url in urls:
            started = time.monotonic()
            with pytest.raises(SourceUnavailable) as failed:
                open_capture(url, policy=policy, timeout_s=timeout_s)
            took.append(time.monotonic() - started)
            answers.add(str(failed.value))
    assert answers == {CANNOT_OPEN}
    assert min(took) >= timeout_s
    assert max(took) - min(took) < 0.5, took
    assert other.connections == 0


def test_a_worker_waiting_out_a_failed_open_stops_at_once() -> None:
    """The wait that makes failures look alike does not hold up removing the camera."""
    worker = SourceWorker("door", f"rtsp://127.0.0.1:{free_port()}/live", timeout_s=5.0,
                          policy=SourcePolicy(steady_failures=True)).start()
    time.sleep(0.5)  # the port refused at once; the open is waiting out its timeout
    assert worker.status.state == "connecting"
    started = time.monotonic()
    assert worker.stop()
    assert time.monotonic() - started < 1.0


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("digest", [None, ("ops", "p@ss")], ids=["open", "digest"])
def test_a_camera_that_refuses_urls_naming_another_host_plays_through_the_relay(
    backend: Backend, digest: tuple[str, str] | None, jpegs: list[bytes],
    picture: npt.NDArray[np.uint8],
) -> None:
    """The decoder names the relay's loopback URL; the camera sees its own in every request
    (and a digest answer computed for it)."""
    with RtspHost(jpegs=jpegs, strict=True, digest=digest) as cam:
        url = cam.url("/live", "ops:p%40ss" if digest else "")
        capture = open_capture(url, policy=SourcePolicy(), timeout_s=3, backend=backend)
        assert _same_picture(_frames(capture), picture)
        uris = [uri for _, uri in cam.requests]
        assert all(uri == "*" or uri.startswith(cam.url("")) for uri in uris), uris
        assert "PLAY" in [method for method, _ in cam.requests]


def test_the_relay_names_the_camera_to_the_camera_and_itself_to_the_decoder() -> None:
    urls = _Urls("rtsp://ops:pw@Cam.Example:8554/live", "127.0.0.1:40000", "10.0.0.7")
    sdp = (b"v=0\r\nm=video 0 RTP/AVP 26\r\n"
           b"a=control:rtsp://10.0.0.7:8554/live/track0\r\n"
           b"a=x-other:rtsp://elsewhere:8554/live\r\n")
    answer = ("RTSP/1.0 200 OK\r\nCSeq: 2\r\nContent-Base: rtsp://cam.example:8554/live/\r\n"
              "RTP-Info: url=rtsp://CAM.example:8554/live/track0;seq=1\r\n"
              f"Content-Type: application/sdp\r\nContent-Length: {len(sdp)}\r\n\r\n")
    packet = b"$\x00\x00\x04abcd"
    out = _ServerStream(urls).feed(packet + answer.encode() + sdp)
    assert out is not None and out.startswith(packet)
    head, _, body = out[len(packet):].partition(b"\r\n\r\n")
    assert b"Content-Base: rtsp://127.0.0.1:40000/live/" in head
    assert b"RTP-Info: url=rtsp://127.0.0.1:40000/live/track0;seq=1" in head
    assert b"a=control:rtsp://127.0.0.1:40000/live/track0" in body
    assert b"a=x-other:rtsp://elsewhere:8554/live" in body  # another host: as it was
    assert f"Content-Length: {len(body)}".encode() in head
    requests = _ClientStream(urls)
    sent = requests.feed(b"SETUP rtsp://127.0.0.1:40000/live/track0 RTSP/1.0\r\nCSeq: 3\r\n")
    assert sent == b""  # not complete yet
    sent = requests.feed(b"Transport: RTP/AVP/TCP;interleaved=0-1\r\n\r\n" + packet)
    assert sent == (b"SETUP rtsp://Cam.Example:8554/live/track0 RTSP/1.0\r\nCSeq: 3\r\n"
                    b"Transport: RTP/AVP/TCP;interleaved=0-1\r\n\r\n" + packet)

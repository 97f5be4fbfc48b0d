"""Which sources the service opens: files only under the source folders (symlinks and ``..``
resolved first), hosts on the allow-list, no redirect or HLS entry to another host, and one
answer for every source that cannot be opened. Real files, real web hosts on two loopback
addresses, real decoders."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest
from scenes import encode
from videos import walking_person_frames, write_video
from webhost import WebHost, mjpeg, playlist, redirect

from app.core.config import Settings
from app.sources import egress
from app.sources.capture import BACKENDS, Backend, open_capture
from app.sources.policy import (
    CANNOT_OPEN,
    HostRule,
    SourcePolicy,
    SourceRefused,
    SourceUnavailable,
)

REPO = Path(__file__).resolve().parents[2]
OTHER_HOST = "127.0.0.2"  # a second loopback address: "another host" for the redirects


@pytest.fixture
def home(tmp_path: Path) -> Path:
    """A MOHE_HOME with a source folder media/ holding a clip, and a clip outside it."""
    (tmp_path / "media").mkdir()
    write_video(tmp_path / "media" / "walk.mp4", walking_person_frames(3), 25)
    write_video(tmp_path / "private.mp4", walking_person_frames(3), 25)
    return tmp_path


@pytest.fixture
def jpegs() -> list[bytes]:
    return [encode(f) for f in walking_person_frames(2)]


def _policy(home: Path, **kw: object) -> SourcePolicy:
    return SourcePolicy(home=home, dirs=(home / "media",), **kw)  # type: ignore[arg-type]


def test_files_outside_the_source_folders_are_refused_with_one_answer(home: Path) -> None:
    (home / "media" / "link.mp4").symlink_to(home / "private.mp4")
    (home / "media" / "up").symlink_to(home)
    policy = _policy(home)
    outside = [
        "/etc/passwd", "/nonexistent/lobby.mp4", str(home / "private.mp4"),
        "media/../private.mp4", "media/link.mp4", "media/up/private.mp4",
        f"file://{home}/private.mp4", str(REPO / "examples" / "frame.jpg"),
    ]
    answers = set()
    for url in outside:
        with pytest.raises(SourceRefused) as refused:
            policy.check(url)
        assert refused.value.status == 422
        assert "/" not in str(refused.value).split("(")[0].removeprefix("source.url: ")
        answers.add(str(refused.value))
        with pytest.raises(SourceRefused):
            open_capture(url, policy=policy)
    assert len(answers) == 1  # whether the file exists or not
    assert answers.pop().startswith("source.url: a file source must lie under")


def test_files_in_the_source_folders_open(home: Path) -> None:
    policy = _policy(home)
    for url in ("media/walk.mp4", str(home / "media" / "walk.mp4"),
                f"file://{home}/media/walk.mp4", "media/./sub/../walk.mp4"):
        policy.check(url)
        capture = open_capture(url, policy=policy)
        try:
            assert capture.grab() is not None
        finally:
            capture.release()


def test_a_source_folder_reached_through_a_symlink_is_allowed(tmp_path: Path) -> None:
    """MOHE_HOME/var may itself be a link to another disk, as in a checkout's worktree."""
    real = tmp_path / "disk" / "var"
    real.mkdir(parents=True)
    write_video(real / "clip.mp4", walking_person_frames(2), 25)
    home = tmp_path / "home"
    home.mkdir()
    (home / "var").symlink_to(real)
    policy = SourcePolicy(home=home, dirs=(home / "var",))
    open_capture("var/clip.mp4", policy=policy).release()


def test_the_shipped_demo_walk_source_is_allowed_by_default() -> None:
    settings = Settings(_env_file=None)
    assert settings.source_folders == [settings.calibrations / "media", settings.home / "var"]
    demo = json.loads((REPO / "calibrations" / "demo-walk.json").read_text())
    SourcePolicy.from_settings(settings).check(demo["source"]["url"])


def test_source_dirs_setting_is_split_like_a_path(tmp_path: Path) -> None:
    settings = Settings(_env_file=None, source_dirs=f"{tmp_path / 'a'}{os.pathsep}{tmp_path}/b")
    assert settings.source_folders == [tmp_path / "a", tmp_path / "b"]


def test_every_file_that_cannot_be_opened_gives_the_same_answer(home: Path) -> None:
    media = home / "media"
    (media / "folder.mp4").mkdir()
    (media / "garbage.mp4").write_bytes(os.urandom(4096))
    (media / "list.m3u8").write_text(f"#EXTM3U\n#EXTINF:1,\nfile://{home}/private.mp4\n")
    os.mkfifo(media / "fifo.mp4")  # opening it for reading would wait for a writer forever
    policy = _policy(home)
    for name in ("missing.mp4", "folder.mp4", "garbage.mp4", "list.m3u8", "fifo.mp4"):
        with pytest.raises(SourceUnavailable) as failed:
            open_capture(f"media/{name}", policy=policy)
        assert str(failed.value) == CANNOT_OPEN


@pytest.mark.parametrize(("rule", "host", "port", "matches"), [
    ("cam.local", "cam.local", 554, True), ("cam.local", "cam.localx", 554, False),
    ("cam.local:8554", "cam.local", 554, False), ("cam.local:8554", "cam.local", 8554, True),
    ("*.cams.example", "a.cams.example", 80, True), ("*.cams.example", "cams.example", 80, False),
    ("*.cams.example", "evil-cams.example", 80, False), ("[::1]:554", "::1", 554, True),
])
def test_host_rules(rule: str, host: str, port: int, matches: bool) -> None:
    assert HostRule.parse(rule).matches(host, port) is matches


def test_hosts_off_the_allow_list_are_refused_before_any_connection() -> None:
    settings = Settings(_env_file=None, source_hosts="cam.local,10.0.0.5:554")
    policy = SourcePolicy.from_settings(settings)
    policy.check("rtsp://admin:pw@10.0.0.5:554/stream1")
    policy.check("http://CAM.local/video.mjpg")
    with WebHost() as web:
        for url in ("rtsp://10.0.0.5:8554/stream1", web.url("/x.mjpg"),
                    "http://cam.local.evil.example/x"):
            with pytest.raises(SourceRefused, match="not in MOHE_SOURCE_HOSTS"):
                open_capture(url, policy=policy)
        assert web.hits == []
    with pytest.raises(ValueError, match="MOHE_SOURCE_HOSTS"):
        Settings(_env_file=None, source_hosts="http://cam.local/")


def test_a_redirect_to_another_host_is_not_followed(jpegs: list[bytes]) -> None:
    with WebHost(OTHER_HOST, {"/stream.mjpg": mjpeg(jpegs)}) as other, \
            WebHost(routes={"/away": redirect(other.url("/stream.mjpg")),
                            "/here": redirect("/stream.mjpg"),
                            "/stream.mjpg": mjpeg(jpegs)}) as cam:
        policy = SourcePolicy()
        with pytest.raises(SourceUnavailable, match=CANNOT_OPEN):
            open_capture(cam.url("/away"), policy=policy, timeout_s=3)
        assert other.hits == []
        capture = open_capture(cam.url("/here"), policy=policy, timeout_s=3)  # the same host
        try:
            assert capture.grab() is not None
        finally:
            capture.release()
        allowed = SourcePolicy(hosts=(HostRule.parse("127.0.0.1"), HostRule.parse(OTHER_HOST)))
        capture = open_capture(cam.url("/away"), policy=allowed, timeout_s=3)
        try:
            assert capture.grab() is not None
        finally:
            capture.release()
        assert other.hits


def test_the_decoder_itself_follows_no_redirect(jpegs: list[bytes]) -> None:
    """The check sees a plain answer; the decoder's own request is then sent elsewhere."""
    answers = iter([mjpeg(jpegs)()])
    with WebHost(OTHER_HOST, {"/stream.mjpg": mjpeg(jpegs)}) as other:
        bounce = redirect(other.url("/stream.mjpg"))
        with WebHost(routes={"/cam": lambda: next(answers, None) or bounce()}) as cam:
            with pytest.raises(SourceUnavailable) as failed:
                open_capture(cam.url("/cam"), policy=SourcePolicy(), timeout_s=3)
            assert str(failed.value) == CANNOT_OPEN
            assert len(cam.hits) == 2
        assert other.hits == []


@pytest.mark.parametrize("layout", ["segment", "variant", "key", "file"])
def test_an_hls_playlist_naming_another_host_is_refused(layout: str) -> None:
    with WebHost(OTHER_HOST, {"/seg0.ts": lambda: (200, {}, b"\x47" * 188)}) as other:
        elsewhere = other.url("/seg0.ts")
        media = "#EXTM3U\n#EXT-X-TARGETDURATION:1\n#EXTINF:1,\n{}\n#EXT-X-ENDLIST\n"
        routes = {
            "segment": {"/live.m3u8": playlist(media.format(elsewhere))},
            "variant": {"/live.m3u8": playlist(
                "#EXTM3U\n#EXT-X-STREAM-INF:BANDWIDTH=1000\nlow/index.m3u8\n"),
                "/low/index.m3u8": playlist(media.format(elsewhere))},
            "key": {"/live.m3u8": playlist(
                f'#EXTM3U\n#EXT-X-KEY:METHOD=AES-128,URI="{elsewhere}"\n#EXTINF:1,\nseg.ts\n')},
            "file": {"/live.m3u8": playlist(media.format("file:///etc/passwd"))},
        }[layout]
        with WebHost(routes=routes) as cam, \
                pytest.raises(SourceUnavailable, match=CANNOT_OPEN):
            open_capture(cam.url("/live.m3u8"), policy=SourcePolicy(), timeout_s=3)
        assert other.hits == []


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("layout", ["redirected segment", "playlist changed after the check"])
def test_what_the_decoder_fetches_on_its_own_stays_on_allowed_hosts(
    layout: str, backend: Backend
) -> None:
    """HLS segments are fetched by the decoder, after the check: a segment that redirects,
    and a live playlist that names another host once the check has passed."""
    segment = b"\x47" + bytes(187)
    with WebHost(OTHER_HOST, {"/seg0.ts": lambda: (200, {}, segment * 50)}) as other:
        media = "#EXTM3U\n#EXT-X-TARGETDURATION:1\n#EXTINF:1,\n{}\n#EXT-X-ENDLIST\n"
        if layout == "redirected segment":
            routes = {"/live.m3u8": playlist(media.format("seg.ts")),
                      "/seg.ts": redirect(other.url("/seg0.ts"))}
        else:
            answers = iter([playlist(media.format("seg.ts"))()])
            changed = playlist(media.format(other.url("/seg0.ts")))
            routes = {"/live.m3u8": lambda: next(answers, None) or changed(),
                      "/seg.ts": lambda: (200, {}, segment * 50)}
        with WebHost(routes=routes) as cam:
            with contextlib.suppress(SourceUnavailable):
                open_capture(cam.url("/live.m3u8"), policy=SourcePolicy(egress=True),
                             timeout_s=3, backend=backend).release()
            assert len(cam.hits) >= 2  # the decoder went on past the check
        assert other.hits == []
        proxy = egress.running()
        assert proxy is not None and proxy.refused > 0


@pytest.fixture
def tls(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A certificate for 127.0.0.1 and 127.0.0.2 that the process trusts (SSL_CERT_FILE)."""
    if shutil.which("openssl") is None:
        pytest.skip("needs the openssl command")
    key, cert = tmp_path / "key.pem", tmp_path / "cert.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
                    "-keyout", str(key), "-out", str(cert), "-subj", "/CN=127.0.0.1",
                    "-addext", f"subjectAltName=IP:127.0.0.1,IP:{OTHER_HOST}"],
                   check=True, capture_output=True)
    monkeypatch.setenv("SSL_CERT_FILE", str(cert))
    both = tmp_path / "server.pem"
    both.write_bytes(cert.read_bytes() + key.read_bytes())
    return both


@pytest.mark.parametrize("backend", BACKENDS)
def test_https_sources_go_through_the_egress_proxy(
    tls: Path, jpegs: list[bytes], backend: Backend
) -> None:
    with WebHost(OTHER_HOST, {"/s.mjpg": mjpeg(jpegs)}, tls=tls) as other, \
            WebHost(routes={"/s.mjpg": mjpeg(jpegs), "/away": redirect(other.url("/s.mjpg"))},
                    tls=tls) as cam:
        policy = SourcePolicy(egress=True)
        before = egress.shared().forwarded
        capture = open_capture(cam.url("/s.mjpg"), policy=policy, backend=backend, timeout_s=3)
        try:
            assert capture.grab() is not None
        finally:
            capture.release()
        assert egress.shared().forwarded > before  # the decoder's tunnel went through it
        with pytest.raises(SourceUnavailable, match=CANNOT_OPEN):
            open_capture(cam.url("/away"), policy=policy, backend=backend, timeout_s=3)
    assert other.hits == []


@pytest.mark.parametrize("backend", BACKENDS)
def test_an_hls_stream_on_its_own_host_plays_through_the_egress_proxy(
    tmp_path: Path, backend: Backend
) -> None:
    ts = write_video(tmp_path / "seg.ts", walking_person_frames(6), 6).read_bytes()
    media = "#EXTM3U\n#EXT-X-VERSION:3\n#EXT-X-TARGETDURATION:1\n" + "".join(
        f"#EXTINF:1.0,\nseg{i}.ts\n" for i in range(3)) + "#EXT-X-ENDLIST\n"
    routes = {"/live.m3u8": playlist(media)}
    routes.update({f"/seg{i}.ts": lambda: (200, {"Content-Type": "video/mp2t"}, ts)
                   for i in range(3)})
    with WebHost(routes=routes) as cam:
        before = egress.shared().forwarded
        capture = open_capture(cam.url("/live.m3u8"), policy=SourcePolicy(egress=True),
                               backend=backend, timeout_s=3)
        frames = 0
        try:
            while capture.grab() is not None:
                frames += 1
        finally:
            capture.release()
    assert frames == 18
    assert egress.shared().forwarded - before >= 4  # the playlist and the three segments

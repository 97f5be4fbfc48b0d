"""Source workers on real decoders: video files (looped or not), a live MJPEG server that is
killed and restarted, and sources that cannot work."""

from __future__ import annotations

import asyncio
import itertools
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import psutil
import pytest
from mjpeg import MjpegServer
from scenes import encode
from videos import walking_person_frames, write_video

from app.sources.capture import BACKENDS, Backend, SourceUnavailable, open_capture
from app.sources.manager import pull
from app.sources.policy import CANNOT_OPEN, SourcePolicy
from app.sources.worker import Backoff, SourceFrame, SourceWorker

FAST = Backoff(initial_s=0.05, max_s=0.4)
REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def clip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """12 frames at 25 fps (0.48 s) of the walking person, 1280×720."""
    return write_video(tmp_path_factory.mktemp("video") / "walk.mp4", walking_person_frames(), 25)


def _wait_for(predicate: Callable[[], bool], timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "condition not reached in time"
        time.sleep(0.02)


def _take(worker: SourceWorker, count: int, fps: float | None = None) -> list[SourceFrame]:
    """Consume ``count`` frames through the same pacing loop the service uses."""
    taken: list[SourceFrame] = []

    async def measure(frame: SourceFrame) -> None:
        taken.append(frame)
        if len(taken) >= count:
            worker.stop(timeout_s=5)

    asyncio.run(asyncio.wait_for(pull(worker, measure, fps), timeout=30))
    return taken


@pytest.mark.parametrize("backend", BACKENDS)
def test_both_backends_decode_the_file(clip: Path, backend: Backend) -> None:
    capture = open_capture(str(clip), backend=backend)
    try:
        assert capture.native_fps == pytest.approx(25.0)
        first = capture.grab()
        frame = capture.retrieve()
        times = [first]
        while (t := capture.grab()) is not None:
            times.append(t)
    finally:
        capture.release()
    assert len(times) == 12
    assert times == sorted(times) and times[-1] - times[0] == pytest.approx(11 / 25, abs=0.01)
    assert frame.shape == (720, 1280, 3)


def test_looping_file_replays_past_its_end(clip: Path) -> None:
    worker = SourceWorker("walk", str(clip), loop=True).start()
    frames = _take(worker, 20)
    assert worker.status.frames_read >= 20 > 12
    # media time goes back to the start when the file loops
    media = [f.media_time_s for f in frames]
    assert any(b < a for a, b in itertools.pairwise(media))
    assert worker.status.state == "stopped"
    assert not worker.alive


def test_file_without_loop_stops_at_its_end(clip: Path) -> None:
    worker = SourceWorker("walk", str(clip), loop=False).start()
    frames = _take(worker, 100)  # the consumer sees the end as None and returns
    assert 1 <= len(frames) <= 12
    assert worker.status.state == "stopped"
    assert worker.status.reason == "end of file"
    assert worker.status.frames_read == 12


def test_fps_skips_frames_instead_of_queueing(clip: Path) -> None:
    worker = SourceWorker("walk", str(clip), loop=True, fps=5).start()
    start = time.monotonic()
    frames = _take(worker, 5, fps=5)
    elapsed = time.monotonic() - start
    s = worker.status
    assert elapsed >= 0.75  # 5 frames at 5 fps: 4 intervals of 0.2 s
    assert s.frames_skipped >= s.frames_read - len(frames) - 1 > 0
    # each frame handed over was the newest one read at that time
    assert [f.index for f in frames] == sorted(f.index for f in frames)


def test_missing_file_is_an_error_that_is_retried(tmp_path: Path) -> None:
    policy = SourcePolicy(home=tmp_path, dirs=(tmp_path,))
    worker = SourceWorker("gone", "lobby.mp4", backoff=FAST, policy=policy).start()
    try:
        _wait_for(lambda: worker.status.reconnects >= 3)
        assert worker.status.state == "error"
        assert worker.status.reason == CANNOT_OPEN
        assert worker.status.url == "lobby.mp4"  # as the profile says it
        assert worker.status.retry_in_s == pytest.approx(0.2, abs=0.21)
    finally:
        assert worker.stop(timeout_s=5)
    assert worker.status.state == "stopped"


def test_a_file_outside_the_source_folders_is_a_permanent_error(tmp_path: Path) -> None:
    policy = SourcePolicy(home=tmp_path, dirs=(tmp_path / "media",))
    worker = SourceWorker("outside", "/etc/passwd", backoff=FAST, policy=policy).start()
    _wait_for(lambda: not worker.alive)
    assert worker.status.state == "error" and worker.status.retry_in_s is None
    assert (worker.status.reason or "").startswith("a file source must lie under the source")


def test_unsupported_scheme_is_a_permanent_error() -> None:
    worker = SourceWorker("ftp", "ftp://user:pw@h/clip.mp4").start()
    _wait_for(lambda: not worker.alive)
    assert worker.status.state == "error"
    assert "unsupported source scheme" in (worker.status.reason or "")
    assert "pw@" not in worker.status.url


def test_unreachable_network_source_is_an_error_with_its_masked_url() -> None:
    with MjpegServer([encode(walking_person_frames(1)[0])]) as server:
        port = server.port
    url = f"http://cam:topsecret@127.0.0.1:{port}/stream.mjpg"
    worker = SourceWorker("down", url, backoff=FAST, timeout_s=2).start()
    try:
        _wait_for(lambda: worker.status.reconnects >= 1)
        assert worker.status.state == "error"
        assert "topsecret" not in str(worker.status.as_dict())
        assert worker.status.url.startswith("http://cam:***@127.0.0.1")
        assert worker.status.reason == CANNOT_OPEN
    finally:
        assert worker.stop(timeout_s=5)


def test_backoff_doubles_up_to_its_cap() -> None:
    backoff = Backoff(initial_s=0.5, max_s=4.0)
    assert [backoff.delay(n) for n in range(1, 7)] == [0.5, 1.0, 2.0, 4.0, 4.0, 4.0]


def _source_threads() -> int:
    return sum(t.name.startswith("mohe-source") for t in threading.enumerate())


def _own_threads() -> int:
    """Python threads of this process, less the test camera's server threads."""
    return sum(
        not (t.name == "mjpeg-server" or "process_request_thread" in t.name
             or t.name.startswith("mohe-egress"))
        for t in threading.enumerate()
    )


def test_mjpeg_camera_killed_and_restarted_comes_back_live_without_leaks() -> None:
    jpegs = [encode(f) for f in walking_person_frames(4)]
    process = psutil.Process()
    children_before = set(process.children(recursive=True))  # other tests' servers
    server = MjpegServer(jpegs, fps=20).start()
    threads_before = _own_threads()
    native_before = process.num_threads()
    worker = SourceWorker("mjpeg", server.url, backoff=FAST, timeout_s=2).start()
    try:
        _wait_for(lambda: worker.status.state == "live" and worker.status.frames_read > 5)
        rss_live = process.memory_info().rss
        for _ in range(3):
            server.kill()
            _wait_for(lambda: worker.status.state == "reconnecting")
            assert worker.status.reason is not None
            read = worker.status.frames_read
            server.start()
            _wait_for(lambda r=read: worker.status.state == "live"
                      and worker.status.frames_read > r)
        assert worker.status.reconnects >= 3
        assert _own_threads() == threads_before + 1  # the reader alone
        native_live = process.num_threads()
        assert process.memory_info().rss - rss_live < 64 * 1024 * 1024
    finally:
        assert worker.stop(timeout_s=5)
        server.kill()
    assert worker.status.state == "stopped"
    assert _source_threads() == 0
    # No thread of the decoder survives either (FFmpeg's own threads are OS threads).
    assert process.num_threads() <= native_before < native_live
    # decoding is in process: no ffmpeg child
    assert set(process.children(recursive=True)) == children_before


def test_open_capture_refuses_a_missing_file() -> None:
    with pytest.raises(SourceUnavailable, match="not found"):
        open_capture("/nonexistent/clip.mp4")


def test_a_retrying_source_logs_one_line_of_ours_and_nothing_of_the_decoders() -> None:
    """Run in a fresh process: the decoders' logging is set up when they first open. RTSP
    goes straight to the decoder, which fails on each attempt."""
    with MjpegServer([b"x"]) as server:
        port = server.port  # closed again: every attempt is refused
    script = f"""
import logging, time
logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s %(message)s")
from app.sources.worker import Backoff, SourceWorker
worker = SourceWorker("door", "rtsp://cam:pw@127.0.0.1:{port}/x",
                      backoff=Backoff(0.05, 0.1), timeout_s=1).start()
while worker.status.reconnects < 6:
    time.sleep(0.02)
worker.stop()
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=60, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert done.returncode == 0, done.stderr
    lines = [line for line in done.stderr.splitlines() if "Deprecat" not in line
             and "from starlette" not in line]
    assert lines == [
        f"WARNING mohe.sources camera door source rtsp://cam:***@127.0.0.1:{port}/x: error "
        "(cannot open the source)",
        f"INFO mohe.sources camera door source rtsp://cam:***@127.0.0.1:{port}/x: stopped",
    ]

"""Cameras the service pulls from, on a real uvicorn: a looping video file measured within
seconds, an MJPEG camera killed and restarted, masked credentials, clean shutdown."""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import httpx
import numpy as np
import psutil
import pytest
from fastapi import FastAPI
from mjpeg import MjpegServer
from pulled import source_threads, until, with_source
from scenes import encode
from support import live_server
from videos import walking_person_frames, write_video


@pytest.fixture(scope="module")
def walk(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """12 frames at 25 fps of a 1.75 m person walking from 10 m to 7 m."""
    return write_video(tmp_path_factory.mktemp("video") / "walk.mp4", walking_person_frames(), 25)


#: A source that delivers frames: ``behind`` is live with fewer frames measured than asked.
LIVE = ("live", "behind")


def test_looping_video_file_is_measured_within_seconds(
    calibrations: Path, app_for: Callable[..., FastAPI], walk: Path
) -> None:
    with_source(calibrations, "lobby", str(walk), loop=True, fps=5)
    with live_server(app_for(source_dirs=[walk.parent])) as url, \
            httpx.Client(base_url=url, timeout=30) as http:
        started = time.monotonic()
        body = until(http, "lobby", lambda s: s["frames_measured"] >= 6)
        assert time.monotonic() - started < 30
        source = body["source"]
        # live, or behind when a loaded machine measures fewer than 5 frames/s
        assert source["state"] in LIVE and source["url"] == str(walk)
        assert source["fps_target"] == 5
        assert source["frames_read"] > 12  # looped past the file's end
        assert source["frames_skipped"] >= source["frames_read"] - source["frames_measured"] - 1
        assert body["frames_processed"] >= source["frames_measured"]
        latest = http.get("/cameras/lobby/latest").json()
        person = max(latest["objects"], key=lambda o: o["confidence"])
        assert person["track_id"] is not None
        assert person["height_m"] == pytest.approx(1.75, rel=0.06)
        jpeg = http.get("/cameras/lobby/latest.jpg")
        assert jpeg.headers["content-type"] == "image/jpeg"
        image = cv2.imdecode(np.frombuffer(jpeg.content, np.uint8), cv2.IMREAD_COLOR)
        assert image.shape == (720, 1280, 3)
        tracks = http.get("/cameras/lobby/tracks").json()["tracks"]
        assert any(t["label"] == "person" for t in tracks)
        assert {t["stream"] for t in tracks} == {"source"}  # one tracker, the source's
        metrics = http.get("/metrics").text
        assert any(f'mohe_source_state{{camera="lobby",state="{state}"}} 1.0' in metrics
                   for state in LIVE)
        assert 'mohe_source_frames_total{camera="lobby",outcome="measured"}' in metrics
        # a push-only camera has no source block
        assert http.get("/cameras/scene").json()["source"] is None
    assert source_threads() == 0


@pytest.mark.slow
@pytest.mark.every_run  # the process's memory is measured: no memo of runs grows in it
def test_mjpeg_camera_killed_and_restarted_comes_back_without_leaks(
    calibrations: Path, app_for: Callable[..., FastAPI]
) -> None:
    process = psutil.Process()
    children_before = set(process.children(recursive=True))  # other tests' servers
    camera = MjpegServer([encode(f) for f in walking_person_frames(4)], fps=15).start()
    with_source(calibrations, "gate", camera.url, fps=4)
    try:
        with live_server(app_for(source_retry_max_s=0.5, source_timeout_s=2)) as url, \
                httpx.Client(base_url=url, timeout=30) as http:
            until(http, "gate", lambda s: s["state"] in LIVE and s["frames_measured"] > 2)
            threads, rss = process.num_threads(), process.memory_info().rss
            for _ in range(3):
                camera.kill()
                body = until(http, "gate", lambda s: s["state"] == "reconnecting")
                assert body["source"]["reason"]
                camera.start()
                measured = body["source"]["frames_measured"]
                until(http, "gate", lambda s, m=measured: s["state"] in LIVE
                       and s["frames_measured"] > m)
            assert until(http, "gate", lambda s: True)["source"]["reconnects"] >= 3
            assert source_threads() == 1
            # the same threads as before the cycles (give or take the test camera's own)
            assert process.num_threads() <= threads + 2
            assert process.memory_info().rss - rss < 64 * 1024 * 1024
    finally:
        camera.kill()
    assert source_threads() == 0
    assert set(process.children(recursive=True)) == children_before


def test_source_password_is_never_shown_or_logged(
    calibrations: Path, app_for: Callable[..., FastAPI], caplog: pytest.LogCaptureFixture
) -> None:
    with MjpegServer([b"x"]) as camera:
        port = camera.port  # closed again: the source stays unreachable
    secret_url = (f"http://admin:hunter2@127.0.0.1:{port}/stream.mjpg;password=hunter3?psw="
                  "hunter4&api_key=hunter5&access_token=hunter6&apikey=hunter7&secret=hunter8")
    with_source(calibrations, "yard", secret_url)
    caplog.set_level(logging.INFO)
    with live_server(app_for(source_retry_max_s=0.2)) as url, \
            httpx.Client(base_url=url, timeout=30) as http:
        body = until(http, "yard", lambda s: s["state"] == "error" and s["reconnects"] >= 2)
        assert body["source"]["url"] == (
            f"http://admin:***@127.0.0.1:{port}/stream.mjpg;password=***?psw=***&api_key=***"
            "&access_token=***&apikey=***&secret=***")
        assert body["source"]["reason"] == "cannot open the source"
        shown = [http.get("/cameras").text, http.get("/cameras/yard").text]
        bad = json.loads((calibrations / "yard.json").read_text())
        bad["source"]["fps"] = -1
        refused = http.put("/cameras/yard", json=bad)
        assert refused.status_code == 422
        shown.append(refused.text)
    for secret in (f"hunter{i}" for i in range(2, 9)):
        assert all(secret not in text for text in shown)
        assert secret not in caplog.text
    assert "admin:***@" in caplog.text


def test_bad_source_scheme_is_refused_naming_the_field(
    calibrations: Path, app_for: Callable[..., FastAPI]
) -> None:
    with live_server(app_for()) as url, httpx.Client(base_url=url, timeout=30) as http:
        profile = json.loads((calibrations / "scene.json").read_text())
        profile["source"] = {"url": "ftp://cam/clip.mp4"}
        r = http.put("/cameras/scene", json=profile)
    assert r.status_code == 422
    assert r.json()["error"] == "invalid_profile"
    assert r.json()["detail"].startswith("source.url: unsupported source scheme 'ftp'")


def test_local_files_outside_the_source_folders_are_refused_before_anything_is_written(
    calibrations: Path, app_for: Callable[..., FastAPI], walk: Path, tmp_path: Path
) -> None:
    (calibrations / "media").mkdir()
    (calibrations / "media" / "up").symlink_to(tmp_path)
    profile = json.loads((calibrations / "scene.json").read_text())
    outside = ["/etc/passwd", "/nonexistent/lobby.mp4", str(walk),
               str(Path(__file__).resolve().parents[2] / "examples" / "frame.jpg"),
               "var/../../../../../../etc/hostname", f"file://{walk}",
               str(calibrations / "media" / "up" / "calibrations" / "scene.json")]
    with live_server(app_for()) as url, httpx.Client(base_url=url, timeout=30) as http:
        answers = set()
        for source in outside:
            profile["source"] = {"url": source}
            r = http.put("/cameras/probe", json=profile)
            assert r.status_code == 422, source
            assert r.json()["error"] == "source_not_allowed"
            answers.add(r.json()["detail"])
        assert http.get("/cameras/probe").status_code == 404
    assert not (calibrations / "probe.json").exists()
    assert len(answers) == 1  # the same whether the file exists or not
    detail = answers.pop()
    assert detail.startswith("source.url: a file source must lie under the source folders")
    assert "/" not in detail.split("(")[0].removeprefix("source.url: ")


def test_relative_sources_are_shown_as_declared_and_unopenable_ones_say_only_that(
    calibrations: Path, app_for: Callable[..., FastAPI], walk: Path, tmp_path: Path
) -> None:
    home = tmp_path / "home"
    (home / "var").mkdir(parents=True)
    (home / "var" / "walk.mp4").write_bytes(walk.read_bytes())
    (home / "var" / "folder.mp4").mkdir()
    with_source(calibrations, "lobby", "var/walk.mp4", loop=True, fps=5)
    with_source(calibrations, "gone", "var/missing.mp4")
    with_source(calibrations, "dir", "var/folder.mp4")
    with live_server(app_for(home=home)) as url, httpx.Client(base_url=url, timeout=30) as http:
        body = until(http, "lobby", lambda s: s["frames_measured"] >= 2)
        assert body["source"]["url"] == "var/walk.mp4"
        for camera in ("gone", "dir"):
            failed = until(http, camera, lambda s: s["state"] == "error")["source"]
            assert failed["reason"] == "cannot open the source"
        listing = http.get("/cameras").text
    assert str(home) not in listing and str(tmp_path) not in listing


def test_hosts_off_the_allow_list_are_refused_at_put(
    calibrations: Path, app_for: Callable[..., FastAPI]
) -> None:
    profile = json.loads((calibrations / "scene.json").read_text())
    with live_server(app_for(source_hosts="cams.example,10.0.0.5:554")) as url, \
            httpx.Client(base_url=url, timeout=30) as http:
        profile["source"] = {"url": "http://169.254.169.254/latest/meta-data"}
        r = http.put("/cameras/probe", json=profile)
        assert r.status_code == 422
        assert r.json() == {"error": "source_not_allowed", "detail": "source.url: host "
                            "'169.254.169.254' is not in MOHE_SOURCE_HOSTS"}
        profile["source"] = {"url": "rtsp://10.0.0.5:554/stream1"}
        assert http.put("/cameras/probe", json=profile).status_code == 201


def test_malformed_source_urls_are_refused_not_a_server_error(
    calibrations: Path, app_for: Callable[..., FastAPI]
) -> None:
    (calibrations / "media").mkdir()
    (calibrations / "media" / "loop.mp4").symlink_to(calibrations / "media" / "loop.mp4")
    profile = json.loads((calibrations / "scene.json").read_text())
    urls = ["http://[::1/x", "rtsp://cam:99999999/x", "http:///x.mjpg", "/media/a\u0000.mp4",
            str(calibrations / "media" / "loop.mp4") + "/x"]
    with live_server(app_for()) as url, httpx.Client(base_url=url, timeout=30) as http:
        for source in urls:
            profile["source"] = {"url": source}
            r = http.put("/cameras/probe", json=profile)
            assert r.status_code == 422, (source, r.text)
            assert r.json()["detail"].startswith("source.url: ")
        assert http.get("/healthz").status_code == 200

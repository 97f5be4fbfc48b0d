"""`mohe estimate VIDEO|URL`: frames of a video file or a live MJPEG camera, with track ids."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import pytest
from mjpeg import MjpegServer
from scenes import encode, render_people, scene_profile
from support import REPO
from videos import walking_person_frames, write_video

from app.cli import main

MODEL = str(REPO / "models/nanodet-m/nanodet-m.onnx")


@pytest.fixture(scope="module")
def walk(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """12 frames at 25 fps of a 1.75 m person walking from 10 m to 7 m."""
    return write_video(tmp_path_factory.mktemp("video") / "walk.mp4", walking_person_frames(), 25)


def _estimate(calibrations: Path, *args: str) -> int:
    return main(["estimate", *args, "--camera", "scene", "--calibrations", str(calibrations),
                 "--model", MODEL])


def _lines(capsys: pytest.CaptureFixture[str]) -> list[dict[str, Any]]:
    return [json.loads(line) for line in capsys.readouterr().out.splitlines()]


def _person(body: dict[str, Any]) -> dict[str, Any]:
    person: dict[str, Any] = max(body["objects"], key=lambda o: o["confidence"])
    return person


@pytest.mark.slow
def test_every_frame_is_measured_with_one_track(walk: Path, calibrations: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    assert _estimate(calibrations, str(walk), "--json") == 0
    lines = _lines(capsys)
    assert [b["seq"] for b in lines] == list(range(1, 13))
    assert [b["time_s"] for b in lines] == pytest.approx([i / 25 for i in range(12)], abs=1e-3)
    people = [_person(b) for b in lines]
    assert len({p["track_id"] for p in people}) == 1
    assert people[-1]["track_height_m"] == pytest.approx(1.75, rel=0.05)


def test_fps_and_max_frames(walk: Path, calibrations: Path,
                            capsys: pytest.CaptureFixture[str]) -> None:
    assert _estimate(calibrations, str(walk), "--json", "--fps", "5", "--max-frames", "2") == 0
    lines = _lines(capsys)
    assert [b["seq"] for b in lines] == [1, 6]  # one frame in five of a 25 fps video
    assert [b["time_s"] for b in lines] == pytest.approx([0.0, 0.2], abs=1e-3)


@pytest.mark.slow
def test_tracks_csv_has_the_settled_height(walk: Path, calibrations: Path, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "tracks.csv"
    assert _estimate(calibrations, str(walk), "--tracks-csv", str(out)) == 0
    printed = capsys.readouterr().out
    assert "person#1" in printed
    rows = list(csv.DictReader(out.open()))
    person = max(rows, key=lambda r: int(r["frames"]))
    assert person["label"] == "person"
    assert int(person["frames"]) == 12
    assert (float(person["first_time"]), float(person["last_time"])) == (0.0, 0.44)
    assert person["ended"] == "true"
    assert person["settled"] == "true"
    assert float(person["height_m"]) == pytest.approx(1.75, rel=0.05)
    assert 0 < float(person["height_sigma_m"]) < 0.1


def test_live_mjpeg_url(calibrations: Path, capsys: pytest.CaptureFixture[str]) -> None:
    jpegs = [encode(f) for f in walking_person_frames(3)]
    with MjpegServer(jpegs, fps=10) as camera:
        assert _estimate(calibrations, camera.url, "--json", "--max-frames", "3") == 0
    lines = _lines(capsys)
    assert len(lines) == 3
    assert all(_person(b)["track_id"] == 1 for b in lines)


def test_missing_video_and_dead_camera_fail_clearly(
    calibrations: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert _estimate(calibrations, "/nonexistent/lobby.mp4") == 1
    assert "'/nonexistent/lobby.mp4' not found" in capsys.readouterr().err
    with MjpegServer([b"x"]) as camera:
        dead = camera.url.replace("127.0.0.1", "viewer:hunter2@127.0.0.1")
    assert _estimate(calibrations, dead) == 1
    err = capsys.readouterr().err
    assert "viewer:***@127.0.0.1" in err
    assert "hunter2" not in err


def test_video_through_url_mode_is_refused(walk: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["estimate", str(walk), "--url", "http://127.0.0.1:9"]) == 2
    assert "measured in process" in capsys.readouterr().err


@pytest.fixture(scope="module")
def gap_walk(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 1.75 m person 8 m ahead beside a 3.2 m one (implausible for a person), for 3
    frames; both gone for 8 frames (longer than 5, shorter than the tracker's retention);
    the 1.75 m person back for 3 frames."""
    profile = scene_profile()
    both = render_people(profile, [(8.0, 1.75, -1.5), (9.0, 3.2, 2.0)])
    empty = render_people(profile, [])
    alone = render_people(profile, [(8.0, 1.75, -1.5)])
    frames = [both] * 3 + [empty] * 8 + [alone] * 3
    return write_video(tmp_path_factory.mktemp("video") / "gap.mp4", frames, 10)


def test_tracks_csv_has_one_row_per_track_and_none_for_rejected_objects(
    gap_walk: Path, calibrations: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "tracks.csv"
    assert _estimate(calibrations, str(gap_walk), "--json", "--tracks-csv", str(out)) == 0
    lines = _lines(capsys)
    reasons = {o["reason"] for b in lines for o in b["objects"]}
    assert "implausible_height" in reasons  # the tall one is seen, and rejected
    rows = list(csv.DictReader(out.open()))
    ids = [int(r["track_id"]) for r in rows]
    assert len(ids) == len(set(ids)), f"one track id in several rows: {ids}"
    assert all(i > 0 for i in ids), f"a rejected object's track in the table: {ids}"
    person = max(rows, key=lambda r: int(r["frames"]))
    assert int(person["frames"]) == 6  # before and after the gap, one track
    assert float(person["height_m"]) == pytest.approx(1.75, rel=0.05)

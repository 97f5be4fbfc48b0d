"""`mohe estimate`: in process, and through a running server with --url."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import pytest
from fastapi import FastAPI
from scenes import encode, render_person, scene_profile
from support import REPO, live_server

from app.cli import main


@pytest.fixture
def images(tmp_path: Path) -> list[Path]:
    paths = []
    for i, (distance, height) in enumerate([(7.0, 1.75), (10.0, 1.6)]):
        path = tmp_path / f"frame{i}.jpg"
        path.write_bytes(encode(render_person(scene_profile(), distance_m=distance,
                                              height_m=height)))
        paths.append(path)
    return paths


def _best(line: str) -> float:
    body = json.loads(line)
    height: float = max(body["objects"], key=lambda o: o["confidence"])["height_m"]
    return height


def test_in_process_json_lines(images: list[Path], calibrations: Path, tmp_path: Path,
                               capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "annotated"
    code = main(["estimate", *map(str, images), "--camera", "scene", "--calibrations",
                 str(calibrations), "--model", str(REPO / "models/nanodet-m/nanodet-m.onnx"),
                 "--json", "--annotate", str(out)])
    assert code == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2
    assert _best(lines[0]) == pytest.approx(1.75, rel=0.05)
    assert _best(lines[1]) == pytest.approx(1.6, rel=0.05)
    assert cv2.imread(str(out / "frame0.annotated.jpg")).shape == (720, 1280, 3)


def test_url_mode_matches_in_process(images: list[Path], calibrations: Path,
                                     app_for: Callable[..., FastAPI],
                                     capsys: pytest.CaptureFixture[str]) -> None:
    # The test server runs the fp32 model (tests/support.make_settings): so does this side.
    main(["estimate", str(images[0]), "--camera", "scene", "--calibrations", str(calibrations),
          "--model", str(REPO / "models/nanodet-m/nanodet-m.onnx"), "--json"])
    local = capsys.readouterr().out.strip()
    with live_server(app_for()) as url:
        assert main(["estimate", str(images[0]), "--camera", "scene", "--url", url,
                     "--json"]) == 0
    remote = capsys.readouterr().out.strip()
    assert json.loads(local)["objects"] == json.loads(remote)["objects"]


def test_human_table_and_errors(images: list[Path], calibrations: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"not an image")
    run = subprocess.run(
        [sys.executable, "-m", "app", "estimate", str(images[0]), str(bad), "--camera", "scene",
         "--calibrations", str(calibrations)],
        capture_output=True, text=True, cwd=REPO, timeout=120,
    )
    assert run.returncode == 1
    assert "person" in run.stdout and " m" in run.stdout
    assert "bad.jpg" in run.stderr and "not a JPEG" in run.stderr


def test_works_from_any_directory_with_the_shipped_camera(images: list[Path],
                                                         tmp_path: Path) -> None:
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    run = subprocess.run(
        [sys.executable, "-m", "app", "estimate", str(images[0]), "--camera", "mohe-paper-00",
         "--json"],
        capture_output=True, text=True, cwd=elsewhere, timeout=120,
    )
    assert run.returncode == 0, run.stderr
    assert json.loads(run.stdout)["camera"] == "mohe-paper-00"


@pytest.mark.parametrize(
    ("args", "words"),
    [(["--camera", "mohe-paper-00", "--method", "vertical"], ["homography", "auto, mohe"]),
     (["--camera", "scene", "--conf", "2"], ["conf", "less than or equal to 1"]),
     (["--camera", "scene", "--classes", "unicorn"], ["unicorn"])],
    ids=["vertical-on-homography", "conf-out-of-range", "unknown-class"],
)
def test_bad_options_are_one_line_errors(images: list[Path], calibrations: Path,
                                         args: list[str], words: list[str]) -> None:
    run = subprocess.run(
        [sys.executable, "-m", "app", "estimate", str(images[0]), "--calibrations",
         str(calibrations), *args],
        capture_output=True, text=True, cwd=REPO, timeout=120,
    )
    assert run.returncode == 2
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mohe: "), run.stderr
    assert all(w in lines[0] for w in words) and "errors.pydantic.dev" not in lines[0]


@pytest.mark.slow
@pytest.mark.skipif(not (REPO / "models/movenet-lightning/movenet-lightning.onnx").is_file(),
                    reason="no MoveNet model (mohe models fetch)")
def test_people_keypoints_flag(images: list[Path], calibrations: Path,
                               app_for: Callable[..., FastAPI],
                               capsys: pytest.CaptureFixture[str]) -> None:
    common = ["estimate", str(images[0]), "--camera", "scene", "--people", "keypoints"]
    # The test server runs the fp32 model (tests/support.make_settings): so does this side.
    local = [*common, "--calibrations", str(calibrations), "--model",
             str(REPO / "models/nanodet-m/nanodet-m.onnx")]
    assert main([*local, "--json"]) == 0
    body = json.loads(capsys.readouterr().out)
    assert body["objects"] and {o["measured_from"] for o in body["objects"]} == {"box"}
    assert body["timings_ms"]["pose"] > 0
    assert main(local) == 0
    assert "from box" in capsys.readouterr().out
    with live_server(app_for()) as url:  # the flag travels to a server as people=keypoints
        assert main([*common, "--url", url, "--json"]) == 0
    remote = json.loads(capsys.readouterr().out)
    assert [o["measured_from"] for o in remote["objects"]] == \
        [o["measured_from"] for o in body["objects"]]
    assert remote["timings_ms"]["pose"] > 0


def test_people_keypoints_without_the_model_says_how_to_fetch_it(
    images: list[Path], calibrations: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setenv("MOHE_HOME", str(tmp_path / "empty-home"))
    code = main(["estimate", str(images[0]), "--camera", "scene", "--calibrations",
                 str(calibrations), "--model", str(REPO / "models/nanodet-m/nanodet-m.onnx"),
                 "--people", "keypoints"])
    err = capsys.readouterr().err
    assert code == 2
    assert "people 'keypoints' needs the pose model" in err and "mohe models fetch" in err


def test_an_unknown_people_value_lists_the_choices(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["estimate", "x.jpg", "--people", "skeleton"])
    assert info.value.code == 2
    err = capsys.readouterr().err  # the choices' quoting differs between Python versions
    assert "--people: invalid choice: 'skeleton' (choose from" in err
    assert "box" in err.rsplit("choose from", 1)[1] and "keypoints" in err


def test_only_the_camera_in_use_reports_its_profile_errors(
    images: list[Path], calibrations: Path
) -> None:
    # Two broken profiles beside the camera in use: their errors are theirs, not this run's.
    (calibrations / "broken.json").write_text('{"image_size": [10]}', encoding="utf-8")
    (calibrations / "junk.json").write_text("not json", encoding="utf-8")

    def estimate(camera: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "app", "estimate", str(images[0]), "--camera", camera,
             "--calibrations", str(calibrations)],
            capture_output=True, text=True, cwd=REPO, timeout=120,
        )

    fine = estimate("scene")
    assert fine.returncode == 0, fine.stderr
    assert "person" in fine.stdout
    assert "broken" not in fine.stderr and "junk" not in fine.stderr, fine.stderr
    # The camera in use is the broken one: its error, once, and nothing of the others.
    broken = estimate("broken")
    assert broken.returncode == 2
    lines = broken.stderr.strip().splitlines()
    assert len(lines) == 1 and "broken" in lines[0] and "image_size" in lines[0], broken.stderr
    assert "junk" not in broken.stderr


def test_the_options_are_settled_once_for_every_image(
    images: list[Path], calibrations: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The camera's options are settled (request, else profile, else default) once per run,
    and every image is measured with that one settlement."""
    import app.pipeline.plan as plan

    settled: list[plan.FrameOptions] = []

    class Counted(plan.FrameOptions):
        def __init__(self, **fields: Any) -> None:
            super().__init__(**fields)
            settled.append(self)

    monkeypatch.setattr(plan, "FrameOptions", Counted)
    code = main(["estimate", *map(str, images * 2), "--camera", "scene", "--calibrations",
                 str(calibrations), "--model", str(REPO / "models/nanodet-m/nanodet-m.onnx"),
                 "--conf", "0.3", "--json"])
    assert code == 0
    assert len(capsys.readouterr().out.strip().splitlines()) == 4
    assert len(settled) == 1 and settled[0].conf == 0.3

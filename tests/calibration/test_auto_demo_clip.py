"""Self-calibration on the shipped demo camera's clip: the CLI and a calibration session.

The demo clip (`bench.demo_video`, what `make run` renders) shows a 1.75 m walker whose
boxes are about 1.36 times taller than wide, under a fixed bar of 1.8: the upright filter
follows the walker's own shape, a refusal names the filter and its option, and
`mohe calibrate auto` and `POST /cameras/{id}/calibration` give one answer on one clip.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt
import pytest
from support import REPO, make_settings, serving

from app.api.app import create_app
from app.calibration.chessboard import iter_frames
from app.camera.store import load_profile
from app.cli import main
from app.detection.detector import Detector
from bench.demo_video import write_demo

MODEL = REPO / "models" / "nanodet-m" / "nanodet-m.onnx"
DEMO = REPO / "calibrations" / "demo-walk.json"
pytestmark = [pytest.mark.model, pytest.mark.slow,
              pytest.mark.skipif(not MODEL.is_file(), reason="no embedded model (make model)")]


@pytest.fixture(scope="module")
def clip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The demo camera's clip, rendered as `make run` renders it."""
    return write_demo(tmp_path_factory.mktemp("demo") / "demo-walk.mp4")


#: The clip's frames the calibrations read: 10 of its 40, 6 m to 12 m and back (each fit keeps
#: 8 observations of the walker, enough to pin the mount).
EVERY = 4


@pytest.fixture(scope="module")
def every_fourth_frame(clip: Path) -> list[npt.NDArray[np.uint8]]:
    return [image for _, image in iter_frames([clip], EVERY)]


def _tiles_profile(folder: Path) -> Path:
    """The demo camera (no source) run in tiles, as the README says to calibrate."""
    data = json.loads(DEMO.read_text())
    data.pop("source")
    data["detector"] = {"input_mode": "tiles"}
    path = folder / "demo-walk.json"
    path.write_text(json.dumps(data))
    return path


def test_auto_calibrates_the_demo_clip_with_the_default_filter(
    tmp_path: Path, clip: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cam = tmp_path / "dw.json"
    code = main(["calibrate", "auto", str(cam), str(clip), "--height-m", "1.75", "--intrinsics",
                 str(DEMO), "--every", str(EVERY), "--model", str(MODEL), "--quiet"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    mount = load_profile(cam).ground.mount
    assert mount is not None  # the clip's camera: 1.5 m up, pitched 4° down
    assert mount.height_m == pytest.approx(1.5, abs=0.05)
    assert mount.pitch_deg == pytest.approx(4.0, abs=0.5)


def test_a_refusal_names_the_filter_that_dropped_the_boxes_and_its_option(
    tmp_path: Path, clip: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["calibrate", "auto", str(tmp_path / "dw.json"), str(clip), "--height-m",
                 "1.75", "--intrinsics", str(DEMO), "--min-aspect", "1.8", "--every", str(EVERY),
                 "--model", str(MODEL), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2
    assert "not upright (height/width at least 1.8)" in err
    assert "lower --min-aspect" in err
    assert "median height/width is 1.3" in err
    assert "Record the walker at more places" not in err
    assert not (tmp_path / "dw.json").exists()


def test_cli_and_calibration_session_give_one_answer_on_one_clip(
    tmp_path: Path, clip: Path, every_fourth_frame: list[npt.NDArray[np.uint8]],
    detector: Detector, capsys: pytest.CaptureFixture[str],
) -> None:
    cli_cam = _tiles_profile(tmp_path)
    assert main(["calibrate", "auto", str(cli_cam), str(clip), "--height-m", "1.75",
                 "--every", str(EVERY), "--model", str(MODEL), "--quiet"]) == 0, (
        capsys.readouterr().err)
    cli = load_profile(cli_cam).ground.mount
    assert cli is not None

    folder = tmp_path / "calibrations"
    folder.mkdir()
    _tiles_profile(folder)
    app = create_app(make_settings(folder, default_camera="demo-walk"),
                     loader=lambda spec, settings: detector)
    with serving(app) as client:
        url = "/cameras/demo-walk/calibration"
        assert client.post(url, json={"height_m": 1.75}).status_code == 201
        for image in every_fourth_frame:
            ok, png = cv2.imencode(".png", image)
            assert ok
            sent = client.post("/estimate?camera=demo-walk", content=png.tobytes(),
                               headers={"Content-Type": "image/png"})
            assert sent.status_code == 200, sent.text
        progress = client.get(url).json()
    fit = progress["fit"]
    assert fit is not None, progress["fit_error"]
    assert progress["frames"] == len(every_fourth_frame)
    assert fit["height_m"] == pytest.approx(cli.height_m, abs=2e-3)
    assert fit["pitch_deg"] == pytest.approx(cli.pitch_deg, abs=0.02)
    assert fit["roll_deg"] == pytest.approx(cli.roll_deg, abs=0.02)

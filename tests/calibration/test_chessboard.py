"""Chessboard intrinsics on boards rendered with a known camera."""

from __future__ import annotations

import io
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.calibration.chessboard import calibrate_chessboard, count_frames, iter_frames
from app.calibration.errors import CalibrationError
from app.calibration.progress import progress_bar

SIZE = (800, 600)
K_TRUE = np.array([[700.0, 0, 405.0], [0, 702.0, 296.0], [0, 0, 1]])
D_TRUE = np.array([-0.12, 0.05, 0.0, 0.0, 0.0])
PATTERN = (9, 6)
SQUARE_M = 0.03


def render_board(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """A 10x7-square board (9x6 inner corners) with a white margin, seen by K_TRUE/D_TRUE.

    Each square is filled between its projected (distorted) corners, so the inner corners
    sit exactly where cv2.projectPoints puts them.
    """
    cols, rows = PATTERN[0] + 1, PATTERN[1] + 1
    image = np.full((SIZE[1], SIZE[0]), 90, np.uint8)

    def quad(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
        pts = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], float) * SQUARE_M
        px, _ = cv2.projectPoints(pts - [SQUARE_M, SQUARE_M, 0], rvec, tvec, K_TRUE, D_TRUE)
        return np.round(px.reshape(-1, 2) * 16).astype(np.int32)  # 4 fractional bits

    cv2.fillPoly(image, [quad(-1, -1, cols + 1, rows + 1)], 255, cv2.LINE_AA, shift=4)
    for r in range(rows):
        for c in range(cols):
            if (r + c) % 2 == 0:
                cv2.fillPoly(image, [quad(c, r, c + 1, r + 1)], 0, cv2.LINE_AA, shift=4)
    return cv2.GaussianBlur(image, (3, 3), 0.6)


def views(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    centre = np.array([PATTERN[0] - 1, PATTERN[1] - 1, 0]) * SQUARE_M / 2
    for _ in range(n):
        angles = np.radians([rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(-15, 15)])
        R = cv2.Rodrigues(angles)[0]
        t = np.array([rng.uniform(-0.06, 0.06), rng.uniform(-0.04, 0.04), rng.uniform(0.45, 0.6)])
        tvec = t - R @ centre
        out.append(render_board(cv2.Rodrigues(R)[0], tvec))
    return out


def write_images(folder: Path, images: list[np.ndarray]) -> list[Path]:
    paths = []
    for i, img in enumerate(images):
        paths.append(folder / f"view{i:02d}.png")
        cv2.imwrite(str(paths[-1]), img)
    return paths


@pytest.fixture(scope="module")
def board_views() -> list[np.ndarray]:
    return views(12)


def test_calibration_recovers_focal_length_within_one_percent(
    board_views: list[np.ndarray], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    blank = np.full((SIZE[1], SIZE[0]), 128, np.uint8)
    paths = write_images(tmp_path, [*board_views, blank])
    result = calibrate_chessboard(paths, pattern=PATTERN, square_m=SQUARE_M, min_views=10)
    assert result.views_used == 12 and result.views_seen == 13
    assert result.image_size == SIZE
    assert result.K[0, 0] == pytest.approx(700.0, rel=0.01)
    assert result.K[1, 1] == pytest.approx(702.0, rel=0.01)
    assert result.K[0, 2] == pytest.approx(405.0, abs=5)
    assert result.coefficients[0] == pytest.approx(-0.12, abs=0.03)
    assert result.rms_px < 0.5
    assert "\r" not in capsys.readouterr().err  # no bar: stderr is not a terminal here


def test_too_few_views_are_refused(board_views: list[np.ndarray], tmp_path: Path) -> None:
    paths = write_images(tmp_path, board_views[:3])
    with pytest.raises(CalibrationError, match=r"only 3 of 3 frames show the whole 9x6 board"):
        calibrate_chessboard(paths, pattern=PATTERN, square_m=SQUARE_M, progress=False)


def test_wrong_pattern_finds_no_views(board_views: list[np.ndarray], tmp_path: Path) -> None:
    paths = write_images(tmp_path, board_views[:2])
    with pytest.raises(CalibrationError, match="only 0 of 2"):
        calibrate_chessboard(paths, pattern=(7, 7), min_views=1, progress=False)


def test_video_frames_are_read_every_nth(board_views: list[np.ndarray], tmp_path: Path) -> None:
    path = tmp_path / "board.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 10, SIZE)
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG video")
    for img in board_views[:6]:
        writer.write(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    writer.release()
    assert count_frames([path], every=2) == 3
    names = [name for name, _ in iter_frames([path], every=2)]
    assert names == [f"{path}#0", f"{path}#2", f"{path}#4"]


def test_unreadable_image_is_reported(tmp_path: Path) -> None:
    bad = tmp_path / "x.png"
    bad.write_text("not an image")
    with pytest.raises(CalibrationError, match="not an image"):
        list(iter_frames([bad]))


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_bar_draws_on_a_terminal_only() -> None:
    tty = _Terminal()
    with progress_bar(4, "frames", stream=tty) as bar:
        for _ in range(4):
            bar.update()
    assert "4/4" in tty.getvalue() and "frames" in tty.getvalue()
    log = io.StringIO()  # a redirected stderr: no carriage-return redraws at all
    with progress_bar(4, "frames", stream=log) as bar:
        for _ in range(4):
            bar.update()
    assert log.getvalue() == ""
    quiet = _Terminal()
    with progress_bar(None, "frames", stream=quiet, enabled=False) as bar:
        bar.update()
    assert quiet.getvalue() == ""

"""The README's shell examples run as written: the blocks marked ``<!-- readme-test: … -->``
against a real uvicorn serving the shipped calibrations (only the port is changed)."""

from __future__ import annotations

import json
import re
import subprocess
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from support import REPO, live_server, make_settings

from app.api.app import create_app
from app.detection.detector import Detector

README = REPO / "README.md"
_BLOCK = re.compile(r"<!-- readme-test: (\w+) -->\n```sh\n(.*?)```", re.S)


def blocks(kind: str) -> list[str]:
    found = [body for k, body in _BLOCK.findall(README.read_text(encoding="utf-8")) if k == kind]
    assert found, f"README has no block marked readme-test: {kind}"
    return found


def run_block(script: str, cwd: Path) -> str:
    """The block run by bash from a copy of the checkout's layout; stdout."""
    done = subprocess.run(["bash", "-euo", "pipefail", "-c", script], cwd=cwd,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, f"{script}\n--- stderr:\n{done.stderr}"
    return done.stdout


@pytest.fixture
def workdir(tmp_path: Path) -> Path:
    """A directory laid out like the checkout (examples, calibrations, .venv), written
    to freely by the examples."""
    for name in ("examples", "calibrations", ".venv"):
        (tmp_path / name).symlink_to(REPO / name)
    return tmp_path


@pytest.fixture
def server(detector: Detector) -> Iterator[str]:
    settings = make_settings(REPO / "calibrations", default_camera="mohe-paper-00")
    with live_server(create_app(settings, loader=lambda spec, s: detector)) as url:
        yield url


def assert_writes_only_under_out(workdir: Path) -> None:
    """The examples left nothing in the checkout but the git-ignored out/, and nothing there
    shares its name with a shipped profile (copying it into calibrations/ replaces none)."""
    assert sorted(p.name for p in workdir.iterdir()) == [
        ".venv", "calibrations", "examples", "out"
    ]
    shipped = {p.name for p in (REPO / "calibrations").iterdir()}
    assert not shipped & {p.name for p in (workdir / "out").iterdir()}


def _json_objects(text: str) -> list[dict[str, object]]:
    """Every top-level JSON object in the output, in order (curl prints no newline after a
    body, so they may run together; the X-Mohe-Result header holds one too)."""
    decoder = json.JSONDecoder()
    out: list[dict[str, object]] = []
    i = text.find("{")
    while i >= 0:
        obj, end = decoder.raw_decode(text, i)
        out.append(obj)
        i = text.find("{", end)
    return out


def _person_height(body: dict[str, object]) -> float:
    objects = body["objects"]
    assert isinstance(objects, list) and objects, body
    best = max(objects, key=lambda o: o["confidence"])
    return float(best["height_m"])


def test_server_examples(server: str, workdir: Path) -> None:
    port = server.rsplit(":", 1)[1]
    for block in blocks("server"):
        out = run_block(block.replace("127.0.0.1:8000", f"127.0.0.1:{port}"), workdir)
        bodies = _json_objects(out)
        # Four requests, four results, each the example person's 1.75 m.
        assert len(bodies) == 4, out
        for body in bodies:
            assert "error" not in body, body
            assert _person_height(body) == pytest.approx(1.75, rel=0.05)
    annotated = cv2.imread(str(workdir / "out" / "annotated.jpg"))
    assert annotated is not None and annotated.shape == (720, 1280, 3)
    assert_writes_only_under_out(workdir)


def test_cli_examples(workdir: Path) -> None:
    for block in blocks("cli"):
        out = run_block(block, workdir)
        assert "person" in out and "1.7" in out, out
        assert _person_height(_json_objects(out)[0]) == pytest.approx(1.75, rel=0.05)
    drawn = cv2.imread(str(workdir / "out" / "estimate.jpg"))
    original = cv2.imread(str(REPO / "examples" / "frame.jpg"))
    assert drawn is not None and drawn.shape == original.shape
    assert np.mean(np.any(drawn != original, axis=2)) > 0.001  # boxes and labels drawn
    assert_writes_only_under_out(workdir)


def test_shipped_list_names_every_shipped_profile() -> None:
    text = README.read_text(encoding="utf-8")
    start = text.index("\nShipped: ")
    paragraph = text[start : text.index("\n\n", start)]
    for profile in sorted((REPO / "calibrations").glob("*.json")):
        assert f"`{profile.name}`" in paragraph, f"README's Shipped: list omits {profile.name}"


def test_examples_output_folder_is_git_ignored() -> None:
    if not (REPO / ".git").exists():
        pytest.skip("not a git checkout")
    done = subprocess.run(["git", "check-ignore", "-q", "out/estimate.jpg"], cwd=REPO,
                          check=False)
    assert done.returncode == 0, "out/ (where the README's examples write) is not git-ignored"


def test_every_page_the_readme_links_to_exists() -> None:
    """The README is a guide that sends readers to docs/: a link to a missing page or
    anchor-less file is a dead end."""
    text = README.read_text(encoding="utf-8")
    targets = re.findall(r"\]\(((?:docs|calibrations|examples|deploy)/[^)#\s]*)", text)
    assert targets, "the README links to no page under docs/"
    missing = sorted({t for t in targets if not (REPO / t).exists()})
    assert not missing, f"README links to missing files: {missing}"

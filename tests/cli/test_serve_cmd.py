"""`mohe serve` as a user runs it: a child process that says where it is once it is ready."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from scenes import encode, render_person, scene_profile
from support import REPO, free_port


def test_serve_prints_its_url_once_ready_and_serves(calibrations: Path) -> None:
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("MOHE_")}
    env.update({"MOHE_PORT": str(port), "MOHE_CALIBRATIONS": str(calibrations),
                "MOHE_DEFAULT_CAMERA": "scene", "PYTHONUNBUFFERED": "1"})
    proc = subprocess.Popen([sys.executable, "-m", "app", "serve"], cwd=REPO, env=env,
                            stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    url = f"http://127.0.0.1:{port}"
    try:
        assert proc.stderr is not None
        deadline = time.monotonic() + 90
        lines = []
        while not any(f"ready at {url}" in line for line in lines):
            assert time.monotonic() < deadline, "".join(lines)
            line = proc.stderr.readline()
            assert line or proc.poll() is None, "".join(lines)
            lines.append(line)
        frame = encode(render_person(scene_profile(), distance_m=8.0, height_m=1.7))
        body = httpx.post(f"{url}/estimate", content=frame, timeout=60).json()
        person = max(body["objects"], key=lambda o: o["confidence"])
        assert person["height_m"] == pytest.approx(1.7, rel=0.05)
        assert httpx.get(f"{url}/readyz").json()["ready"] is True
    finally:
        proc.terminate()
        rest = proc.communicate(timeout=30)[1]
    # uvicorn shuts down gracefully, then re-raises the SIGTERM it caught.
    assert proc.returncode in (0, -signal.SIGTERM)
    assert "Application shutdown complete" in rest


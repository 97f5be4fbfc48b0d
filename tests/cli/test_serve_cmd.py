"""`mohe serve` as a user runs it: a child process that says where it is once it is ready."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest
from scenes import encode, render_person, scene_profile
from support import REPO, free_port, service_env


def test_serve_prints_its_url_once_ready_and_serves(calibrations: Path) -> None:
    port = free_port()
    env = service_env()
    env.update({"MOHE_PORT": str(port), "MOHE_CALIBRATIONS": str(calibrations),
                "MOHE_DEFAULT_CAMERA": "scene", "PYTHONUNBUFFERED": "1"})
    proc = subprocess.Popen([sys.executable, "-m", "app", "serve"], cwd=REPO, env=env,
                            stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    url = f"http://127.0.0.1:{port}"
    try:
        assert proc.stderr is not None
        deadline = time.monotonic() + 90
        lines: list[str] = []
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



def _catches_sighup(pid: int) -> bool:
    """True once the process catches SIGHUP (its bit in /proc/PID/status SigCgt)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigCgt:"):
            return bool(int(line.split()[1], 16) & (1 << (signal.SIGHUP - 1)))
    return False


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs Linux /proc")
def test_sighup_while_starting_neither_kills_nor_is_lost(calibrations: Path) -> None:
    port = free_port()
    env = service_env()
    env.update({"MOHE_PORT": str(port), "MOHE_CALIBRATIONS": str(calibrations),
                "MOHE_DEFAULT_CAMERA": "scene", "PYTHONUNBUFFERED": "1"})
    # SIGHUP's default action (end the process), whatever this test runner inherited.
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "serve"], cwd=REPO, env=env, stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGHUP, signal.SIG_DFL),
    )
    url = f"http://127.0.0.1:{port}"
    sent = 0
    lines: list[str] = []
    assert proc.stderr is not None
    reader = threading.Thread(target=lambda: lines.extend(proc.stderr or ()), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 90
        while not _catches_sighup(proc.pid):
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.002)
        maps = Path(f"/proc/{proc.pid}/maps").read_text()
        # A hangup as early as the process can take one: before the model runtime loads.
        proc.send_signal(signal.SIGHUP)
        sent += 1
        assert "onnxruntime" not in maps, "SIGHUP was caught only once the model had loaded"
        # More all through the start (imports, model load, the handler taking over).
        ready = False
        while not ready:
            assert proc.poll() is None, f"killed by the SIGHUP sent #{sent} while starting"
            assert time.monotonic() < deadline, "never became ready"
            time.sleep(0.1)
            proc.send_signal(signal.SIGHUP)
            sent += 1
            with contextlib.suppress(httpx.TransportError):
                ready = httpx.get(f"{url}/readyz", timeout=2).status_code == 200
        assert httpx.get(f"{url}/cameras/scene").status_code == 200
        time.sleep(0.5)
        assert proc.poll() is None
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        reader.join(timeout=10)
    log = "".join(lines)
    assert proc.returncode in (0, -signal.SIGTERM), log
    # The hangups were not lost: the calibrations folder was read again.
    assert "cameras reloaded" in log, log
    assert sent > 2


def _signal_bits(pid: int) -> tuple[bool, bool]:
    """(SIGHUP ignored, SIGHUP caught) by the process now."""
    bit, ignored, caught = 1 << (signal.SIGHUP - 1), False, False
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigIgn:"):
            ignored = bool(int(line.split()[1], 16) & bit)
        elif line.startswith("SigCgt:"):
            caught = bool(int(line.split()[1], 16) & bit)
    return ignored, caught


def _image_command() -> list[str]:
    """The container image's ENTRYPOINT and CMD (exec form), as the container starts them."""
    lines = (REPO / "Dockerfile").read_text().splitlines()
    argv: list[str] = []
    for word in ("ENTRYPOINT ", "CMD "):
        argv += json.loads([line for line in lines if line.startswith(word)][-1]
                           .removeprefix(word))
    return argv


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs Linux /proc")
def test_sighup_before_python_runs_does_not_end_the_service_the_image_starts(
    calibrations: Path,
) -> None:
    """The image's own command (and `make run`, which starts the service the same way,
    tests/test_deploy.py) ignores SIGHUP from its first instruction: hangups sent before
    the interpreter has even started are ignored, and once the service runs it still
    catches one to reload, though it inherited the signal ignored."""
    port = free_port()
    env = service_env()
    env.update({"MOHE_PORT": str(port), "MOHE_CALIBRATIONS": str(calibrations),
                "MOHE_DEFAULT_CAMERA": "scene", "PYTHONUNBUFFERED": "1",
                "PYTHONPATH": str(REPO),
                "PATH": f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"})
    proc = subprocess.Popen(
        _image_command(), cwd=REPO, env=env, stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGHUP, signal.SIG_DFL),
    )
    url = f"http://127.0.0.1:{port}"
    lines: list[str] = []
    assert proc.stderr is not None
    reader = threading.Thread(target=lambda: lines.extend(proc.stderr or ()), daemon=True)
    reader.start()
    before_python = sent = 0
    try:
        deadline = time.monotonic() + 90
        while True:  # the moment the launcher ignores it, before Python can catch it
            ignored, caught = _signal_bits(proc.pid)
            assert not caught, "Python started with SIGHUP not ignored by the launcher"
            assert proc.poll() is None and time.monotonic() < deadline
            if ignored:
                break
        while not _signal_bits(proc.pid)[1]:  # a hangup a millisecond until Python catches it
            proc.send_signal(signal.SIGHUP)
            before_python += 1
            assert proc.poll() is None, "killed by a SIGHUP before Python ran"
            assert time.monotonic() < deadline
            time.sleep(0.001)
        ready = False
        while not ready:
            assert proc.poll() is None, f"killed by a SIGHUP ({sent} sent while starting)"
            assert time.monotonic() < deadline, "never became ready"
            proc.send_signal(signal.SIGHUP)
            sent += 1
            time.sleep(0.05)
            with contextlib.suppress(httpx.TransportError):
                ready = httpx.get(f"{url}/readyz", timeout=2).status_code == 200
        reloads = "".join(lines).count("cameras reloaded")
        proc.send_signal(signal.SIGHUP)  # once running: a reload, not an exit
        while "".join(lines).count("cameras reloaded") == reloads:
            assert proc.poll() is None and time.monotonic() < deadline, "".join(lines)
            time.sleep(0.05)
        assert httpx.get(f"{url}/cameras/scene").status_code == 200
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        reader.join(timeout=10)
    assert proc.returncode in (0, -signal.SIGTERM), "".join(lines)
    assert before_python >= 1

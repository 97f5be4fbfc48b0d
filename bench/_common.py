"""What the service benchmarks share: the server as a subprocess, percentiles, tables, JSON.

The server runs as its own process (``python -m app serve``, settings from ``MOHE_*``) so
its RSS is its own and the load generator's CPU shows up as what it is: another process
on the same cores, as a real client on the same machine would be.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import psutil

from app.camera.profile import CameraProfile
from app.core.paths import DEFAULT_MODEL_PATH

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"
MODEL = REPO / DEFAULT_MODEL_PATH
_MIB = 1024 * 1024


def percentiles_ms(values_s: Sequence[float], qs: Sequence[int] = (50, 90, 99)) -> dict[str, float]:
    """{"p50": ms, ...} of latencies given in seconds (NaN for an empty list)."""
    if not values_s:
        return {f"p{q}": float("nan") for q in qs}
    arr = np.asarray(values_s, np.float64) * 1e3
    return {f"p{q}": float(np.percentile(arr, q)) for q in qs}


def print_table(title: str, headers: Sequence[str], rows: Sequence[Sequence[object]]) -> None:
    """A plain-text table: floats with one decimal, columns right-aligned to fit."""

    def cell(value: object) -> str:
        return f"{value:.1f}" if isinstance(value, float) else str(value)

    text = [[cell(v) for v in row] for row in rows]
    widths = [max(len(h), *(len(r[i]) for r in text)) for i, h in enumerate(headers)]
    print(f"\n{title}")
    print("  ".join(h.rjust(w) for h, w in zip(headers, widths, strict=True)))
    print("  ".join("-" * w for w in widths))
    for row in text:
        print("  ".join(c.rjust(w) for c, w in zip(row, widths, strict=True)))


def write_json(name: str, payload: dict[str, Any]) -> Path:
    """bench/results/<name>.json (git ignores the folder), with the machine it ran on."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    machine = {
        "cpus": os.cpu_count(),
        "load_avg_1m": os.getloadavg()[0],
        "python": sys.version.split()[0],
    }
    path.write_text(json.dumps({"machine": machine, **payload}, indent=2, default=float))
    return path


def free_port() -> int:
    """A free loopback TCP port (the kernel's choice)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


@dataclass
class RssSampler:
    """Samples a process's resident set every ``period_s`` in a daemon thread; MiB."""

    process: psutil.Process
    period_s: float = 0.05
    peak_mib: float = 0.0
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def now_mib(self) -> float:
        return float(self.process.memory_info().rss) / _MIB

    def reset_peak(self) -> None:
        self.peak_mib = self.now_mib()

    def _loop(self) -> None:
        while not self._stop.wait(self.period_s):
            try:
                self.peak_mib = max(self.peak_mib, self.now_mib())
            except psutil.NoSuchProcess:
                return

    def start(self) -> None:
        self.reset_peak()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)


@dataclass
class Server:
    """A running ``python -m app serve``: its URL, process and RSS sampler."""

    url: str
    process: psutil.Process
    rss: RssSampler
    settings: dict[str, str]


@contextmanager
def serve(
    profile: CameraProfile,
    *,
    threads: int | None,
    workers: int | None,
    input_mode: str | None = None,
    ready_timeout_s: float = 120.0,
    model: Path = MODEL,
    extra_env: dict[str, str] | None = None,
) -> Iterator[Server]:
    """Start the service on a free port with one camera (``profile``), wait until /readyz
    says 200, yield it, then stop it (SIGTERM, then SIGKILL after 10 s). ``threads`` /
    ``workers``: MOHE_THREADS / MOHE_INFERENCE_WORKERS, None for the service's default.
    ``extra_env``: more MOHE_* settings."""
    with tempfile.TemporaryDirectory(prefix="mohe-bench-") as tmp:
        data = profile.model_dump(mode="json", exclude_none=True)
        if input_mode is not None:
            data["detector"] = {"input_mode": input_mode}
        (Path(tmp) / f"{profile.id}.json").write_text(json.dumps(data))
        port = free_port()
        settings = {
            "MOHE_HOST": "127.0.0.1",
            "MOHE_PORT": str(port),
            "MOHE_CALIBRATIONS": tmp,
            "MOHE_MODEL": str(model),
            "MOHE_DEFAULT_CAMERA": profile.id,
            "MOHE_LOG_LEVEL": "warning",
        }
        if threads is not None:
            settings["MOHE_THREADS"] = str(threads)
        if workers is not None:
            settings["MOHE_INFERENCE_WORKERS"] = str(workers)
        settings.update(extra_env or {})
        env = {k: v for k, v in os.environ.items() if not k.startswith("MOHE_")} | settings
        proc = subprocess.Popen([sys.executable, "-m", "app", "serve"], cwd=REPO, env=env)
        url = f"http://127.0.0.1:{port}"
        try:
            _wait_ready(url, proc, ready_timeout_s)
            sampler = RssSampler(psutil.Process(proc.pid))
            sampler.start()
            try:
                yield Server(url, sampler.process, sampler, settings)
            finally:
                sampler.stop()
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _wait_ready(url: str, proc: subprocess.Popen[bytes], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    with httpx.Client(base_url=url, timeout=2.0) as http:
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"the server exited during startup with code {proc.returncode}")
            try:
                if http.get("/readyz").status_code == 200:
                    return
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"the server at {url} was not ready after {timeout_s} s")
            time.sleep(0.1)

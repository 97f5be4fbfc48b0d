"""Helpers shared by the service tests: settings, readiness, a live uvicorn on loopback."""

from __future__ import annotations

import fcntl
import hashlib
import os
import socket
import tempfile
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import numpy.typing as npt
import uvicorn
from fastapi import FastAPI
from fastapi.testclient import TestClient

from app.core.config import Settings
from app.core.paths import DEFAULT_MODEL_PATH
from app.core.types import F32
from app.detection.detector import (
    Detector,
    DetectorOutput,
    InferenceOutputs,
    InputPlan,
    ModelInfo,
    PreparedFrame,
)
from app.server.protocols import uvicorn_config

REPO = Path(__file__).resolve().parents[1]
KITTI = REPO.parent / "shared" / "data" / "kitti"


@contextmanager
def one_at_a_time(name: str) -> Iterator[None]:
    """Hold the machine-wide lock ``name`` (a file in the temp folder): a set-up that writes a
    shared place (an apt install, the provisioned model in models/) runs in one test process
    at a time, however many pytest-xdist workers or checkouts run the suite."""
    path = Path(tempfile.gettempdir()) / f"mohe-tests-{name}.lock"
    with path.open("a") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(held, fcntl.LOCK_UN)


def make_settings(calibrations: Path, **overrides: Any) -> Settings:
    """Settings for a test app: no environment involved."""
    values: dict[str, Any] = {
        "calibrations": calibrations, "model": REPO / DEFAULT_MODEL_PATH,
        "default_camera": "scene", **overrides,
    }
    return Settings(_env_file=None, **values)


def wait_until(test: Callable[[], object], what: str, timeout_s: float = 30.0) -> None:
    """Wait for ``test()`` to be true: a state the code under test reaches, not a length of
    time (``timeout_s`` only bounds a wait that would otherwise hang; ``what`` says what never
    happened)."""
    deadline = time.monotonic() + timeout_s
    while not test():
        assert time.monotonic() < deadline, what
        time.sleep(0.01)


def wait_ready(client: TestClient | httpx.Client, timeout_s: float = 60.0) -> None:
    """Poll /readyz until 200."""
    deadline = time.monotonic() + timeout_s
    while client.get("/readyz").status_code != 200:
        assert time.monotonic() < deadline, "service never became ready"
        time.sleep(0.05)


@contextmanager
def serving(app: FastAPI) -> Iterator[TestClient]:
    """An in-process client of a ready app."""
    with TestClient(app, raise_server_exceptions=False) as client:
        wait_ready(client)
        yield client


def free_port() -> int:
    """A free TCP port on the loopback interface."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


#: The uvicorn server behind each `live_server` base URL, while it runs.
_SERVERS: dict[str, uvicorn.Server] = {}


def connections_from(url: str, address: str) -> int:
    """The connections the `live_server` at ``url`` holds open from ``address`` (uvicorn's
    own count: HTTP connections it has accepted and not yet seen close)."""
    held = list(_SERVERS[url].server_state.connections)
    return sum(1 for c in held if getattr(c, "client", None) and c.client[0] == address)


@contextmanager
def live_server(app: FastAPI, settings: Settings | None = None, **config: Any) -> Iterator[str]:
    """Run ``app`` under a real uvicorn on a free loopback port, configured as `mohe serve`
    configures it (its protocol limits from ``settings``, default ones if None); yields the
    base URL."""
    port = free_port()
    options = {"host": "127.0.0.1", "port": port, "log_level": "warning", **config}
    server = uvicorn.Server(uvicorn_config(app, settings or Settings(_env_file=None), **options))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while not server.started:
            assert thread.is_alive(), "uvicorn exited during startup"
            assert time.monotonic() < deadline, "uvicorn did not start"
            time.sleep(0.05)
        with httpx.Client(base_url=url) as http:
            wait_ready(http)
        _SERVERS[url] = server
        yield url
    finally:
        _SERVERS.pop(url, None)
        server.should_exit = True
        thread.join(timeout=10)


class RunMemo:
    """Each distinct detector input run once per test process: `install` puts this in front of
    ``Detector._run`` (one ONNX Runtime ``session.run`` of a prepared input tensor), which
    then answers from memory when the same model (its file's SHA-256 and providers), on the
    same lane (its main session or its fewer-threads shared one), ran the same tensor
    (shape, dtype and a SHA-1 of its bytes) before: the outputs are that run's, copied.

    The suite sends the same frames many times (every app's warm-up runs one blank frame
    per camera; a calibration's twelve walker frames are sent in five tests, each a 1280x720
    frame in nine tiles), and what it checks is what the service does with the detections,
    which are the real model's either way. A run is real when ``enabled`` is false (tests
    marked ``every_run``: the detector's runs are what they check), and when the detector
    has a memory shrink pending for that session (that run carries the run options).
    At most ``max_bytes`` of outputs are kept, the least recently used dropped first."""

    def __init__(self, max_bytes: int = 256 << 20) -> None:
        self.enabled = True
        self.max_bytes = max_bytes
        self.hits = 0
        self.misses = 0
        self._outputs: OrderedDict[tuple[Any, ...], list[F32]] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    def install(self) -> None:
        """Answer every `Detector` of this process from the memo (while ``enabled``); once."""
        real = Detector._run
        if getattr(real, "memo", None) is not None:
            return
        memo = self

        def _run(detector: Detector, tensor: F32, session: Any = None) -> list[F32]:
            lane = session if session is not None else detector._session
            if not memo.enabled or id(lane) in detector._shrink_next:
                return real(detector, tensor, session)
            data = np.ascontiguousarray(tensor)
            key = (detector.info.sha256, detector.info.providers,
                   lane is detector._shared_session, data.shape, data.dtype.str,
                   hashlib.sha1(data.data).digest())
            with memo._lock:
                known = memo._outputs.get(key)
                if known is not None:
                    memo._outputs.move_to_end(key)
                    memo.hits += 1
            if known is not None:
                return [out.copy() for out in known]
            outs = real(detector, tensor, session)
            memo._keep(key, [out.copy() for out in outs])
            return outs

        _run.memo = memo  # type: ignore[attr-defined]
        setattr(Detector, "_run", _run)  # noqa: B010 (a method of the class, for every instance)

    def _keep(self, key: tuple[Any, ...], outs: list[F32]) -> None:
        size = sum(out.nbytes for out in outs)
        with self._lock:
            self.misses += 1
            if size > self.max_bytes or key in self._outputs:
                return
            self._outputs[key] = outs
            self._bytes += size
            while self._bytes > self.max_bytes:
                _, dropped = self._outputs.popitem(last=False)
                self._bytes -= sum(out.nbytes for out in dropped)


class StandInDetector:
    """The real detector with test knobs: ``delay_s`` before each run, a ``gate`` each run
    waits for (closed when ``gated``), ``fail_next`` to raise once as a failing ONNX session
    would, and ``runs``, the number of detect calls."""

    def __init__(self, inner: Detector, *, delay_s: float = 0.0, gated: bool = False) -> None:
        self.inner = inner
        self.delay_s = delay_s
        self.gate = threading.Event()
        if not gated:
            self.gate.set()
        self.fail_next = False
        self.runs = 0

    @property
    def class_names(self) -> tuple[str, ...]:
        return self.inner.class_names

    @property
    def info(self) -> ModelInfo:
        return self.inner.info

    def detect(self, image_bgr: npt.NDArray[np.uint8], *, input_mode: str | None = None,
               conf: float | None = None, regions: npt.ArrayLike | None = None) -> DetectorOutput:
        job = self.prepare(image_bgr, input_mode=input_mode, conf=conf, regions=regions)
        return self.finish(job, self.infer(job))

    def prepare(self, image_bgr: npt.NDArray[np.uint8], *, input_mode: str | None = None,
                conf: float | None = None, regions: npt.ArrayLike | None = None,
                plan: InputPlan | None = None) -> PreparedFrame:
        return self.inner.prepare(image_bgr, input_mode=input_mode, conf=conf, regions=regions,
                                  plan=plan)

    def infer(self, job: PreparedFrame, *, shared: bool = False) -> InferenceOutputs:
        """The session run, where the knobs act (as a slow or failing session would)."""
        self.runs += 1
        self.gate.wait(timeout=30)
        if self.delay_s:
            time.sleep(self.delay_s)
        if self.fail_next:
            self.fail_next = False
            raise RuntimeError("[ONNXRuntimeError] : 6 : RUNTIME_EXCEPTION : simulated")
        return self.inner.infer(job, shared=shared)

    def finish(self, job: PreparedFrame, outputs: InferenceOutputs) -> DetectorOutput:
        return self.inner.finish(job, outputs)

    def plan(
        self, width: int, height: int, input_mode: str | None = None,
        regions: npt.ArrayLike | None = None,
    ) -> InputPlan:
        return self.inner.plan(width, height, input_mode, regions)


def service_env() -> dict[str, str]:
    """The environment for a spawned ``mohe``: this runner's, less its ``MOHE_*`` settings,
    with ONNX Runtime on one thread (the tests check behaviour, not speed, and spinning
    intra-op threads of several processes would only fight over the cores)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MOHE_")}
    env["MOHE_THREADS"] = "1"
    return env


def open_raw_stream(url: str, path: str = "/stream?camera=scene") -> socket.socket:
    """A plain socket to ``url``'s server, upgraded to a WebSocket at ``path`` by hand (so a
    test can send frames no client library would); the 101 answer read. Caller closes it."""
    parsed = httpx.URL(url)
    sock = socket.create_connection((parsed.host, parsed.port), timeout=10)
    sock.sendall(f"GET {path} HTTP/1.1\r\nHost: mohe\r\n".encode()
                 + b"Upgrade: websocket\r\nConnection: Upgrade\r\n"
                 b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                 b"Sec-WebSocket-Version: 13\r\n\r\n")
    answer = b""
    while b"\r\n\r\n" not in answer:
        answer += sock.recv(4096)
    assert answer.startswith(b"HTTP/1.1 101"), answer
    return sock


class ManualClock:
    """A clock a test moves by hand: calling it gives ``now`` (seconds)."""

    def __init__(self, now: float = 100.0) -> None:
        self.now = now

    def __call__(self) -> float:
        return self.now


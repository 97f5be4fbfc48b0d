"""Fixtures shared by the service tests: the real detector and apps built on it.

Cost: an app costs about a CPU second to start (its warm-up runs the detector once per
camera; the memo of runs, `RUNS`, answers the same blank frames for the apps after the first
of a process), so tests that only read from an app share one per module (`module_app_for`);
tests that edit cameras or count frames get their own (`app_for`, `client`). Every
profiles folder a test may edit is its own tmp folder. ``pytest --cpu-durations=N`` lists
the N tests that took the most CPU seconds (this process plus the children it waited for),
which a loaded machine does not inflate the way it inflates ``--durations`` (without
pytest-xdist: its workers' numbers stay in the workers).

`make test` runs the suite on pytest-xdist workers, two per core (at most 4): every test
module is one ``loadgroup`` group (its module-scoped apps start once), the groups with the
most ``slow`` tests are handed out first, session fixtures start once per worker, servers
bind free loopback ports, and what a test writes goes to its tmp folder (screenshots to
test-output/, one file per test). Set-ups that write a shared place take
`support.one_at_a_time`; tests of several modules that must not overlap share an
``xdist_group`` mark. Each distinct detector input runs once per process (`RUNS`), except
in tests marked ``every_run``.
"""

from __future__ import annotations

import os
import time
from collections import Counter
from collections.abc import Callable, Generator, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from scenes import astronaut_bgr, encode, render_person, scene_profile
from support import REPO, RunMemo, live_server, make_settings, one_at_a_time, serving

from app.api.app import create_app
from app.camera.store import save_profile
from app.core.config import Settings
from app.core.paths import DEFAULT_MODEL_PATH
from app.detection.detector import Detector
from app.models.provision import ensure_default_model
from app.pipeline.detector_sessions import DetectorSpec
from app.pipeline.estimate import DetectorLike

Loader = Callable[[DetectorSpec, Settings], DetectorLike]

# Every ONNX Runtime session the tests start (in-process services and CLIs, and the `mohe`
# processes they spawn, which inherit this) runs a frame on one intra-op thread unless the
# caller chooses: the detections are the same, and beside the suite's other threads and
# pytest-xdist's other worker a second spinning thread only burns CPU (about a quarter more
# per frame here).
os.environ.setdefault("MOHE_THREADS", "1")

#: The detector runs of this test process, each distinct input run once (`support.RunMemo`):
#: the suite sends the same frames again and again, and every app's warm-up runs the same
#: blank frame per camera. Off for the tests marked ``every_run``.
RUNS = RunMemo()


@pytest.fixture(scope="session")
def nanodet_path() -> Path:
    """The embedded model; provisioned here only when a bare `pytest` runs before `make model`
    (by one worker, while the others wait for it)."""
    with one_at_a_time("model"):
        return ensure_default_model(REPO / DEFAULT_MODEL_PATH)


@pytest.fixture(scope="session")
def detector(nanodet_path: Path) -> Detector:
    """The embedded NanoDet-m: one ONNX Runtime session shared by every test, on one
    intra-op thread. Its detections are bit-identical to the default's; on this 2-core
    machine, where the tests' own servers, clients and frame threads run beside it, one
    thread spends about a third less CPU per frame and is no slower."""
    return Detector.from_path(nanodet_path, intra_op_threads=1)


@pytest.fixture(scope="session")
def astronaut() -> npt.NDArray[np.uint8]:
    """scikit-image's bundled public-domain NASA photo (512×512), BGR like cv2.imdecode."""
    return astronaut_bgr()


def _write_calibrations(folder: Path) -> Path:
    """The synthetic scene camera and the shipped paper camera 00, in ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    save_profile(scene_profile(), folder / "scene.json")
    (folder / "mohe-paper-00.json").write_bytes(
        (REPO / "calibrations" / "mohe-paper-00.json").read_bytes()
    )
    return folder


def _builder(calibrations: Path, detector: Detector) -> Callable[..., FastAPI]:
    def build(loader: Loader | None = None, **overrides: Any) -> FastAPI:
        return create_app(
            make_settings(calibrations, **overrides),
            loader=loader or (lambda path, settings: detector),
        )

    return build


@pytest.fixture
def calibrations(tmp_path: Path) -> Path:
    """A profiles folder of this test's own: the scene camera and the paper camera 00."""
    return _write_calibrations(tmp_path / "calibrations")


@pytest.fixture
def app_for(calibrations: Path, detector: Detector) -> Callable[..., FastAPI]:
    """Build an app on this test's calibrations sharing the one real detector session."""
    return _builder(calibrations, detector)


@pytest.fixture(scope="module")
def module_calibrations(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same profiles, one folder per test module: for apps its tests only read from."""
    return _write_calibrations(tmp_path_factory.mktemp("calibrations"))


@pytest.fixture(scope="module")
def module_app_for(module_calibrations: Path, detector: Detector) -> Callable[..., FastAPI]:
    """`app_for` on the module's folder, for an app (or server) the module's tests share:
    they must not edit its cameras, nor count on counters starting at zero."""
    return _builder(module_calibrations, detector)


@pytest.fixture
def client(app_for: Callable[..., FastAPI]) -> Iterator[TestClient]:
    """An in-process client of an app of this test's own."""
    with serving(app_for()) as c:
        yield c


@pytest.fixture(scope="module")
def module_client(module_app_for: Callable[..., FastAPI]) -> Iterator[TestClient]:
    """An in-process client of one app for the module (see `module_app_for`); a module whose
    tests only read overrides ``client`` with it."""
    with serving(module_app_for()) as c:
        yield c


@pytest.fixture
def url(app_for: Callable[..., FastAPI]) -> Iterator[str]:
    """The base URL of a real uvicorn server on loopback running the default test app."""
    with live_server(app_for()) as base:
        yield base


@pytest.fixture(scope="session")
def frame_jpeg() -> bytes:
    """A JPEG of the scene camera with a 1.75 m person 7 m ahead."""
    data: bytes = encode(render_person(scene_profile(), distance_m=7.0, height_m=1.75))
    return data


# -- CPU seconds per test (``--cpu-durations=N``) --------------------------------------------


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--cpu-durations", type=int, default=None, metavar="N",
        help="list the N tests that used the most CPU seconds (0: all), with the total",
    )


def _cpu_s() -> float:
    times = os.times()
    return times.user + times.system + times.children_user + times.children_system


_CPU: dict[str, float] = {}


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> Generator[
        None, object, object]:
    # set-up, call and teardown: the module's servers a test starts run under its marks too
    RUNS.enabled = item.get_closest_marker("every_run") is None
    if item.config.getoption("cpu_durations") is None:
        return (yield)
    start = _cpu_s()
    try:
        return (yield)
    finally:
        _CPU[item.nodeid] = _cpu_s() - start


def pytest_terminal_summary(terminalreporter: Any, config: pytest.Config) -> None:
    count = config.getoption("cpu_durations")
    if count is None or not _CPU:
        return
    ranked = sorted(_CPU.items(), key=lambda kv: -kv[1])
    shown = ranked if count == 0 else ranked[:count]
    terminalreporter.write_sep("=", f"most CPU seconds ({len(shown)} of {len(ranked)} tests)")
    for nodeid, seconds in shown:
        terminalreporter.write_line(f"{seconds:8.2f}s cpu  {nodeid}")
    total = sum(_CPU.values())
    wall = time.monotonic() - config.stash.get(_STARTED, time.monotonic())
    terminalreporter.write_line(
        f"{total:8.1f}s cpu in tests (setup, call, teardown), {_cpu_s():.1f}s cpu in all, "
        f"{wall:.1f}s wall; load average {os.getloadavg()[0]:.1f}"
    )


_STARTED = pytest.StashKey[float]()


# -- parallel workers (``make test``: ``-n N --dist loadgroup``) ------------------------------


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Under pytest-xdist's ``loadgroup``, every test module is one group, so its module-scoped
    apps and servers start once, on one worker; a test marked ``xdist_group("name")`` joins
    that group instead (tests of several modules that must not run at once). The groups are
    handed out in the order of the collection, which this sets: those holding the most tests
    marked ``slow`` first (a real fleet, whole clips, model builds: tens of seconds on one
    worker), so that no long group starts last and keeps one worker busy after the others
    have finished; then the rest, the largest first (`pytest_configure` keeps xdist from
    reordering them by size alone)."""
    if "PYTEST_XDIST_WORKER" not in os.environ:
        return
    group: dict[str, str] = {}
    for item in items:
        marker = item.get_closest_marker("xdist_group")
        if marker is None:
            name = item.nodeid.split("::", 1)[0]
            item.add_marker(pytest.mark.xdist_group(name))
        else:
            name = str(marker.args[0] if marker.args else marker.kwargs.get("name", ""))
        group[item.nodeid] = name
    tests = Counter(group.values())
    slow = Counter(group[item.nodeid] for item in items
                   if item.get_closest_marker("slow") is not None)
    # stable: the order within a group is kept
    items.sort(key=lambda item: (-slow[group[item.nodeid]], -tests[group[item.nodeid]]))


def pytest_configure(config: pytest.Config) -> None:
    config.stash[_STARTED] = time.monotonic()
    config.addinivalue_line(
        "markers", "every_run: every detector input goes to ONNX Runtime, none is answered "
        "from the suite's memo of runs (tests of the runs themselves: sessions, lanes, memory)")
    RUNS.install()
    # pytest-xdist's controller would hand the groups out by their number of tests, however
    # long each takes: the collection's order (`pytest_collection_modifyitems`) is kept.
    if getattr(config.option, "loadscopereorder", None):
        config.option.loadscopereorder = False

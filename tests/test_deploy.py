"""What can be checked of the install and container files without Docker: every install goes
through a lock file with hashes that covers pyproject.toml, the model stage's code runs without
the dev-only packages, the runtime stage runs as a non-root user with a /healthz HEALTHCHECK,
and the compose file mounts the calibrations."""

from __future__ import annotations

import importlib.metadata
import json
import os
import re
import shlex
import signal
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import pytest
import yaml
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from app.models.provision import BUILD_LOCK, BUILD_REQUIREMENTS
from app.models.quantize import int8_path, stale_reason

REPO = Path(__file__).resolve().parents[1]
DEV_LOCK = REPO / "requirements-dev.lock"
IMAGE_LOCK = REPO / "requirements.lock"
_PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==(\S+?)\s*(?:\\|$)")


def lock_pins(path: Path) -> dict[str, str]:
    """{canonical name: version} of a pip-style lock; asserts every pin carries a sha256."""
    pins: dict[str, str] = {}
    for block in re.split(r"\n(?=\S)", path.read_text(encoding="utf-8")):
        if block.startswith("#") or not block.strip():
            continue
        pin = _PIN.match(block)
        assert pin, f"{path.name}: not an exact pin: {block.splitlines()[0]}"
        assert "--hash=sha256:" in block, f"{path.name}: {pin[1]} has no hash"
        pins[canonicalize_name(pin[1])] = pin[2]
    return pins


def pyproject() -> dict[str, Any]:
    data: dict[str, Any] = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
    return data


def assert_satisfied(requirements: list[str], pins: dict[str, str], lock: str) -> None:
    """Each requirement (other than mohe's own extras) is pinned in the lock, inside its range."""
    for text in requirements:
        req = Requirement(text)
        name = canonicalize_name(req.name)
        if name == "mohe":
            continue
        assert name in pins, f"{lock} lacks {text} (run `make lock`)"
        assert req.specifier.contains(pins[name], prereleases=True), (
            f"{lock} pins {name}=={pins[name]}, outside {text} (run `make lock`)"
        )


def _instructions(text: str) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) per Dockerfile line, with continuations joined."""
    joined = re.sub(r"\\\n", " ", text)
    out = []
    for line in joined.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


@pytest.fixture(scope="module")
def runtime_stage() -> list[tuple[str, str]]:
    """The instructions of the last stage, the one the image runs."""
    steps = _instructions((REPO / "Dockerfile").read_text())
    starts = [i for i, (word, _) in enumerate(steps) if word == "FROM"]
    assert len(starts) >= 2, "the Dockerfile should be multi-stage (model build, slim runtime)"
    return steps[starts[-1]:]


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    data: dict[str, Any] = yaml.safe_load((REPO / "docker-compose.yml").read_text())
    return data


def test_runtime_runs_as_a_non_root_user(runtime_stage: list[tuple[str, str]]) -> None:
    users = [args for word, args in runtime_stage if word == "USER"]
    assert users, "no USER in the runtime stage: the container would run as root"
    user = users[-1].split(":")[0]  # the last USER is the one CMD runs as
    assert user not in ("root", "0")
    # The user exists: created in this stage with a non-zero uid.
    created = " ".join(args for word, args in runtime_stage if word == "RUN")
    assert re.search(rf"useradd\b.*\b{re.escape(user)}\b", created)
    uid = re.search(r"--uid\s+(\d+)", created)
    assert uid is None or int(uid.group(1)) != 0


def test_healthcheck_probes_healthz(runtime_stage: list[tuple[str, str]]) -> None:
    checks = [args for word, args in runtime_stage if word == "HEALTHCHECK"]
    assert len(checks) == 1
    assert "CMD" in checks[0] and "/healthz" in checks[0]
    assert re.search(r"--timeout=\d+s", checks[0])


def test_image_serves_with_the_cli_and_fetches_the_model_like_make(
    runtime_stage: list[tuple[str, str]],
) -> None:
    steps = _instructions((REPO / "Dockerfile").read_text())
    runs = " ".join(args for word, args in steps if word == "RUN")
    assert "mohe models fetch" in runs
    assert "mohe models fetch" in (REPO / "Makefile").read_text()
    assert image_command(runtime_stage)[-2:] == ["mohe", "serve"]


def image_command(runtime_stage: list[tuple[str, str]]) -> list[str]:
    """The runtime stage's ENTRYPOINT followed by its CMD (both in exec form, JSON lists),
    as the container runs them when `docker run` is given no command."""
    argv: list[str] = []
    for word in ("ENTRYPOINT", "CMD"):
        argv += json.loads([args for w, args in runtime_stage if w == word][-1])
    return argv


def make_run_recipe() -> str:
    """The shell line `make run` runs."""
    text = (REPO / "Makefile").read_text()
    recipe = re.search(r"^run:.*\n((?:\t.*\n)+)", text, re.MULTILINE)
    assert recipe, "no run target in the Makefile"
    return recipe.group(1).strip()


def test_launchers_ignore_sighup_before_python_runs(
    runtime_stage: list[tuple[str, str]],
) -> None:
    """An ignored signal stays ignored across exec: the image and `make run` start the
    service with SIGHUP ignored, so a hangup before its handler is installed (while Python
    starts) cannot end it; the service then catches it to reload."""
    shell, flag, script, _name, *command = image_command(runtime_stage)
    assert (shell, flag) == ("sh", "-c") and command == ["mohe", "serve"]
    first, _, rest = script.partition(";")
    assert shlex.split(first) == ["trap", "", "HUP"] and shlex.split(rest) == ["exec", "$@"]
    line = make_run_recipe()
    first, _, rest = line.partition(";")
    assert shlex.split(first) == ["trap", "", "HUP"], line
    words = shlex.split(rest)
    assert "exec" in words and words[-2].endswith("mohe") and words[-1] == "serve", line
    # Nothing that starts the image replaces its entry point (which would lose the trap); a
    # command (compose) or args (Kubernetes) only replaces the CMD and keeps it.
    k8s = list(yaml.safe_load_all((REPO / "deploy/k8s/deployment.yaml").read_text()))
    containers = [c for doc in k8s if doc and doc.get("kind") == "Deployment"
                  for c in doc["spec"]["template"]["spec"]["containers"]]
    fleet = yaml.safe_load((REPO / "deploy/fleet/docker-compose.yml").read_text())
    single = yaml.safe_load((REPO / "docker-compose.yml").read_text())
    services = [v for k, v in {**fleet["services"], **single["services"]}.items()
                if str(v.get("image", "")).startswith("mohe")]
    assert containers and len(services) >= 4
    for spec in [*containers, *services]:
        assert "entrypoint" not in spec, spec  # compose
    for spec in containers:
        assert "command" not in spec, spec  # Kubernetes: command replaces the ENTRYPOINT


def test_a_command_given_to_the_image_runs_with_sighup_ignored(
    runtime_stage: list[tuple[str, str]],
) -> None:
    """`docker run IMAGE mohe calibrate ...` (any command in place of the CMD) starts under
    the image's launcher, so it too begins with SIGHUP ignored, and with its arguments as
    given (spaces and quotes intact)."""
    launcher = image_command(runtime_stage)[:4]
    script = "grep SigIgn /proc/self/status; printf '<%s>' \"$@\""
    out = subprocess.run([*launcher, "sh", "-c", script, "x", "a b", "it's"],
                         capture_output=True, text=True, check=True, timeout=10).stdout
    ignored = int(out.split()[1], 16)
    assert ignored & (1 << (signal.SIGHUP - 1)), out
    assert out.rstrip().endswith("<a b><it's>"), out


def test_compose_mounts_the_calibrations_read_only(compose: dict[str, Any]) -> None:
    service = compose["services"]["mohe"]
    mounted = service["environment"]["MOHE_CALIBRATIONS"]
    volumes = [v.split(":") for v in service["volumes"]]
    assert ["./calibrations", mounted, "ro"] in volumes
    assert (REPO / "calibrations").is_dir()


def test_compose_prometheus_scrapes_metrics(compose: dict[str, Any]) -> None:
    prom = compose["services"]["prometheus"]
    config_path = next(v.split(":")[0] for v in prom["volumes"] if "prometheus.yml" in v)
    config = yaml.safe_load((REPO / config_path).read_text())
    job = next(j for j in config["scrape_configs"] if j["job_name"] == "mohe")
    assert job["metrics_path"] == "/metrics"
    port = compose["services"]["mohe"]["ports"][0].split(":")[-1]
    assert job["static_configs"][0]["targets"] == [f"mohe:{port}"]


def test_locks_pin_every_dependency_with_hashes() -> None:
    meta = pyproject()
    runtime = meta["project"]["dependencies"]
    extras = meta["project"]["optional-dependencies"]
    build = meta["build-system"]["requires"]
    dev, image = lock_pins(DEV_LOCK), lock_pins(IMAGE_LOCK)
    assert_satisfied(runtime + extras["int8"] + extras["dev"] + build, dev, DEV_LOCK.name)
    assert_satisfied(runtime + extras["int8"] + build, image, IMAGE_LOCK.name)
    # The image runs the versions the tests ran: a subset of the dev lock, same versions.
    assert {name: dev.get(name) for name in image} == image
    # No dev-only package slipped into the image.
    assert not {"pytest", "mypy", "scikit-image"} & set(image)
    # The model conversion's throwaway venv: pinned too, TensorFlow and tf2onnx as provision says.
    assert_satisfied(list(BUILD_REQUIREMENTS), lock_pins(BUILD_LOCK), BUILD_LOCK.name)


def test_linters_are_pinned_exactly() -> None:
    dev = pyproject()["project"]["optional-dependencies"]["dev"]
    for tool in ("mypy", "ruff"):
        (spec,) = [Requirement(r).specifier for r in dev if Requirement(r).name == tool]
        assert [s.operator for s in spec] == ["=="], f"{tool} is not pinned exactly: {spec}"


def _make_rule(target: str) -> tuple[str, list[str]]:
    """(prerequisites, recipe lines) of one Makefile rule."""
    text = (REPO / "Makefile").read_text().replace("\\\n", " ")
    found = re.search(rf"^{re.escape(target)}:([^\n]*)\n((?:\t[^\n]*\n)*)", text, re.M)
    assert found, f"no {target} rule in the Makefile"
    return found[1], [line.strip() for line in found[2].splitlines()]


def test_make_installs_the_venv_from_the_lock() -> None:
    prerequisites, recipe = _make_rule("$(STAMP)")
    assert "$(LOCK)" in prerequisites.split() and "pyproject.toml" in prerequisites.split()
    assert re.search(r"^LOCK\s*:?=\s*requirements-dev\.lock$",
                     (REPO / "Makefile").read_text(), re.M)
    installs = [line for line in recipe if "pip install" in line]
    assert installs[0].endswith("--require-hashes -r $(LOCK)")
    assert all("--no-deps" in line for line in installs[1:]), installs
    for target in ("run", "test", "lint"):
        assert "$(STAMP)" in _make_rule(target)[0].split(), target


def test_ci_lints_before_it_tests() -> None:
    steps = [line.strip() for line in (REPO / ".ci" / "run").read_text().splitlines()
             if line.strip().startswith("make ")]
    assert steps[:2] == ["make lint", "make test"]


def test_image_installs_from_the_lock() -> None:
    steps = _instructions((REPO / "Dockerfile").read_text())
    installs = [args for word, args in steps if word == "RUN" and "pip install" in args]
    assert len(installs) == 2, installs
    assert "--require-hashes -r requirements.lock" in installs[0]
    assert "--no-deps" in installs[1]
    copied = " ".join(args for word, args in steps if word == "COPY")
    assert "requirements.lock" in copied


def _blocker(modules: set[str]) -> str:
    """Python source that makes ``modules`` (top-level names) unimportable."""
    return (
        "import importlib.abc, sys\n"
        f"BLOCKED = {sorted(modules)!r}\n"
        "class Blocker(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.partition('.')[0] in BLOCKED:\n"
        "            raise ModuleNotFoundError(f'{name} is not in the image', name=name)\n"
        "        return None\n"
        "sys.meta_path.insert(0, Blocker())\n"
    )


def dev_only_modules() -> set[str]:
    """Top-level import names of the packages in the dev lock but not in the image's lock."""
    dev_only = set(lock_pins(DEV_LOCK)) - set(lock_pins(IMAGE_LOCK))
    modules = {
        module for module, dists in importlib.metadata.packages_distributions().items()
        if dists and all(canonicalize_name(d) in dev_only for d in dists)
    }
    assert {"skimage", "pytest", "matplotlib", "PIL"} <= modules
    return modules


@pytest.mark.slow
@pytest.mark.model
def test_model_stage_runs_without_dev_packages(nanodet_path: Path, tmp_path: Path) -> None:
    """The image's model stage (`mohe models fetch` in a venv from requirements.lock) imports
    and runs only what the image installs: here with every dev-only package unimportable, on
    the provisioned models (linked into a fresh home), it checks the fp32 model, renders the
    INT8 calibration tensors and finds the digest its sidecar records; then it quantises
    the fp32 model on two of those tensors, as a stale INT8 model would be made again."""
    assert stale_reason(nanodet_path, int8_path(nanodet_path)) is None, "run `make model`"
    home = tmp_path / "home"
    for model in (REPO / "models").iterdir():
        (home / "models" / model.name).mkdir(parents=True)
        for file in model.iterdir():
            (home / "models" / model.name / file.name).symlink_to(file)
    blocked = dev_only_modules()
    script = _blocker(blocked) + (
        "try:\n"
        "    import skimage\n"
        "except ModuleNotFoundError:\n"
        "    pass\n"
        "else:\n"
        "    raise SystemExit('the blocker let scikit-image through')\n"
        "from pathlib import Path\n"
        "from app.cli import main\n"
        "from app.models import quantize\n"
        "code = main(['models', 'fetch'])\n"
        "fp32 = Path('home/models/nanodet-m/nanodet-m.onnx')\n"
        "frames = quantize.calibration_frames()[:1]\n"
        "quantize.quantize_int8(fp32, Path('small-int8.onnx'),\n"
        "                       quantize.calibration_tensors(fp32, frames)[:2])\n"
        "print('dev-only modules loaded:', sorted(set(sys.modules) & set(BLOCKED)))\n"
        "raise SystemExit(code)\n"
    )
    env = {**os.environ, "MOHE_HOME": str(home), "PYTHONPATH": str(REPO)}
    done = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=300, check=False)
    out = done.stdout + done.stderr
    assert done.returncode == 0, out
    assert "nanodet-m-int8.onnx is up to date" in out, out
    assert "dev-only modules loaded: []" in out, out
    # Nothing was made again: the links still point at the provisioned files.
    side = home / "models" / "nanodet-m" / "nanodet-m-int8.json"
    assert side.is_symlink()
    assert json.loads(side.read_text())["calibration"]["tensors"] > 0
    assert (tmp_path / "small-int8.onnx").stat().st_size > 1_000_000


def test_every_data_file_of_the_package_is_installed() -> None:
    """The image installs mohe as a wheel, not from the checkout: each non-Python file under
    app/ (web pages, the scene's person image, the build venv's lock) is package data."""
    patterns: dict[str, list[str]] = pyproject()["tool"]["setuptools"]["package-data"]
    installed = {path for package, globs in patterns.items() for glob in globs
                 for path in (REPO / package.replace(".", "/")).glob(glob)}
    data = {path for path in (REPO / "app").rglob("*") if path.is_file()
            and path.suffix not in (".py", ".pyc") and "__pycache__" not in path.parts}
    missing = sorted(str(path.relative_to(REPO)) for path in data - installed)
    assert not missing, f"not package data, so a wheel install (the image) lacks: {missing}"

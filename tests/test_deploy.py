"""What can be checked of the container files without Docker: the runtime stage runs as a
non-root user with a /healthz HEALTHCHECK, and the compose file mounts the calibrations."""

from __future__ import annotations

import re
import shlex
from pathlib import Path
from typing import Any

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]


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
    cmd = [args for word, args in runtime_stage if word == "CMD"][-1]
    assert shlex.split(cmd.strip("[]").replace(",", " ")) == ["mohe", "serve"]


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

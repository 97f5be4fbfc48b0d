"""schemathesis against the service's own OpenAPI document: zero 5xx responses, and every
error a JSON {"error", "detail"} body. Bounded: a few dozen examples per operation and mode."""

from __future__ import annotations

from pathlib import Path
from typing import Any, cast

import pytest
import schemathesis
from fastapi import FastAPI
from hypothesis import HealthCheck, given, settings
from scenes import scene_profile
from schemathesis import GenerationMode
from schemathesis.core.result import Ok
from schemathesis.python.asgi import get_client
from support import make_settings, wait_ready

from app.api.app import create_app
from app.camera.store import save_profile
from app.detection.detector import Detector

EXAMPLES_PER_MODE = 60
Operation = schemathesis.APIOperation[Any, Any, Any, Any]


@pytest.fixture(scope="module")
def app(tmp_path_factory: pytest.TempPathFactory, detector: Detector) -> FastAPI:
    """The service on the scene camera and a corrupt one (so error paths are reachable)."""
    folder: Path = tmp_path_factory.mktemp("calibrations")
    save_profile(scene_profile(), folder / "scene.json")
    (folder / "broken.json").write_text("{")
    return create_app(make_settings(folder), loader=lambda p, s: detector)


def _operations(app: FastAPI) -> list[Operation]:
    """The document's operations, with the app started and ready.

    schemathesis runs the ASGI lifespan in-process and its pytest plugin ends it after each
    test, so every test starts (and warms) the service afresh here.
    """
    with get_client(cast(Any, app)) as client:
        wait_ready(cast(Any, client))  # a requests session: the same get() as httpx's
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    operations = []
    for result in schema.get_all_operations():
        assert isinstance(result, Ok), result  # the document itself is valid
        operations.append(result.ok())
    return operations


def test_document_lists_every_http_route(app: FastAPI) -> None:
    labels = {op.label for op in _operations(app)}
    assert labels == {
        "POST /estimate", "GET /cameras", "GET /cameras/{camera_id}",
        "GET /cameras/{camera_id}/latest", "GET /healthz", "GET /readyz", "GET /metrics",
        "GET /cameras/{camera_id}/frame.jpg", "GET /cameras/{camera_id}/geometry",
        "PUT /cameras/{camera_id}/roi", "POST /cameras/{camera_id}/markers", "POST /ws-ticket",
        "POST /measure", "POST /cameras/{camera_id}/calibration",
        "GET /cameras/{camera_id}/calibration", "DELETE /cameras/{camera_id}/calibration",
        "POST /cameras/{camera_id}/calibration/commit",
        "GET /cameras/{camera_id}/latest.jpg", "GET /cameras/{camera_id}/tracks",
        "PUT /cameras/{camera_id}", "DELETE /cameras/{camera_id}", "POST /cameras/reload",
    }


def _fuzz(operation: Operation, mode: GenerationMode) -> set[int]:
    """Statuses seen for ``operation``; fails on a 5xx or an error that is not JSON."""
    seen: set[int] = set()

    @settings(max_examples=EXAMPLES_PER_MODE, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    @given(case=operation.as_strategy(generation_mode=mode))
    def check(case: schemathesis.Case[Any]) -> None:
        response = case.call()
        seen.add(response.status_code)
        assert response.status_code < 500, (case.as_curl_command(), response.text[:300])
        if response.status_code >= 400:
            body = response.json()
            assert set(body) == {"error", "detail"}, body

    check()
    return seen


@pytest.mark.slow
@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE],
                         ids=lambda m: m.value)
def test_no_server_errors(app: FastAPI, mode: GenerationMode) -> None:
    operations = _operations(app)
    if mode is GenerationMode.NEGATIVE:
        # Only these have inputs a schema can call invalid (a camera id is any string).
        bodies = {"POST /estimate", "POST /measure", "POST /cameras/{camera_id}/calibration"}
        operations = [op for op in operations if op.label in bodies]
    statuses = {op.label: _fuzz(op, mode) for op in operations}
    # The fuzzer reached the refusals, not only the happy paths.
    assert statuses["POST /estimate"] & {400, 415, 422}
    if mode is GenerationMode.NEGATIVE:
        assert 422 in statuses["POST /estimate"]
        assert 422 in statuses["POST /measure"]

"""Liveness, readiness (503 while warming up), Prometheus metrics and the OpenAPI document."""

from __future__ import annotations

import re
import time
from collections.abc import Callable

from fastapi import FastAPI
from fastapi.testclient import TestClient
from scenes import encode, render_person, scene_profile
from support import StandInDetector

from app.core.config import Settings
from app.detection.detector import Detector
from app.pipeline.detector_sessions import DetectorSpec


def test_healthz(client: TestClient) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}


def test_readyz_is_503_until_warmed_up(app_for: Callable[..., FastAPI],
                                       detector: Detector) -> None:
    gated = StandInDetector(detector, gated=True)

    def loader(spec: DetectorSpec, settings: Settings) -> StandInDetector:
        return gated

    with TestClient(app_for(loader=loader)) as client:
        assert client.get("/healthz").status_code == 200
        waiting = client.get("/readyz")
        assert waiting.status_code == 503 and waiting.json()["ready"] is False
        refused = client.post("/estimate", content=b"\xff\xd8\xff")
        assert refused.status_code == 503 and refused.json()["error"] == "not_ready"
        gated.gate.set()
        deadline = time.monotonic() + 30
        while client.get("/readyz").status_code != 200:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        ready = client.get("/readyz").json()
        assert ready["cameras_ready"] == 2 and ready["cameras_error"] == 0


def test_metrics_after_a_request(client: TestClient) -> None:
    frame = encode(render_person(scene_profile(), distance_m=8.0, height_m=1.8))
    assert client.post("/estimate", content=frame).status_code == 200
    client.post("/estimate", content=b"nope")
    text = client.get("/metrics").text
    assert 'mohe_requests_total{method="POST",route="/estimate",status="200"} 1.0' in text
    assert 'mohe_requests_total{method="POST",route="/estimate",status="400"} 1.0' in text
    assert 'mohe_frames_processed_total{camera="scene"} 1.0' in text
    assert 'mohe_objects_measured_total{camera="scene",label="person"}' in text
    assert 'mohe_stage_duration_seconds_count{stage="inference"} 1.0' in text
    assert "mohe_detector_inference_seconds_bucket" in text
    assert 'mohe_detector_runs_total{lane="alone"} 1.0' in text  # one frame, on its own
    assert 'mohe_camera_up{camera="mohe-paper-00"} 1.0' in text
    assert "mohe_model_info" in text
    assert "mohe_active_streams 0.0" in text


def test_openapi_document(client: TestClient) -> None:
    doc = client.get("/openapi.json").json()
    assert doc["openapi"].startswith("3.")
    estimate = doc["paths"]["/estimate"]["post"]
    assert set(estimate["requestBody"]["content"]) == {
        "image/jpeg", "image/png", "image/webp", "image/bmp", "multipart/form-data",
        "application/json",
    }
    params = {p["name"] for p in estimate["parameters"]}
    assert params == {"camera", "conf", "classes", "method", "input_mode", "sigma_px",
                      "include_implausible", "people", "annotate"}
    assert {"400", "404", "413", "415", "422", "503"} <= set(estimate["responses"])
    schema = doc["components"]["schemas"]["MeasuredObject"]["properties"]
    assert {"height_m", "height_sigma_m", "distance_m", "in_roi", "foot_px"} <= set(schema)
    for path in ("/cameras", "/cameras/{camera_id}", "/cameras/{camera_id}/latest",
                 "/healthz", "/readyz", "/metrics"):
        assert path in doc["paths"]


def test_docs_work_offline_and_are_counted_by_route(client: TestClient) -> None:
    page = client.get("/docs")
    assert page.status_code == 200
    # Every asset the page loads is served by mohe itself: no CDN on a camera network.
    assets = re.findall(r'(?:src|href)="([^"]+)"', page.text)
    assert assets and all(a.startswith("/") for a in assets), assets
    for asset in assets:
        assert client.get(asset).status_code == 200, asset
    client.get("/openapi.json")
    text = client.get("/metrics").text
    assert 'route="/docs"' in text and 'route="/openapi.json"' in text
    assert 'route="/docs-assets/{path}"' in text
    client.get("/no-such-page")
    assert 'mohe_requests_total{method="GET",route="unmatched",status="404"}' in client.get(
        "/metrics").text

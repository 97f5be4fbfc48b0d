"""The Grafana board in deploy/grafana: provisioned by docker-compose next to Prometheus, and
every metric and label its PromQL names is one the running service exports."""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from typing import Any

import pytest
import yaml
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families
from scenes import encode, render_person, scene_profile

REPO_DEPLOY = "deploy/grafana"
_SUFFIXES = {"counter": ("_total",), "histogram": ("_bucket", "_sum", "_count"),
             "gauge": ("",), "info": ("_info",)}
_METRIC = re.compile(r"\b(mohe_[a-z0-9_]+)\b")
_SELECTOR = re.compile(r"\b(mohe_[a-z0-9_]+)\{([^}]*)\}")
_BY = re.compile(r"\bby \(([^)]*)\)\s*\(\s*(?:rate|increase)\((mohe_[a-z0-9_]+)")


@pytest.fixture(scope="module")
def dashboard() -> dict[str, Any]:
    from support import REPO

    data: dict[str, Any] = json.loads(
        (REPO / REPO_DEPLOY / "dashboards" / "mohe-fleet.json").read_text()
    )
    return data


def _queries(dashboard: dict[str, Any]) -> list[str]:
    exprs = [t["expr"] for p in dashboard["panels"] for t in p.get("targets", [])]
    exprs += [v["query"]["query"] for v in dashboard["templating"]["list"]]
    return exprs


@pytest.fixture(scope="module")
def exported(client_with_traffic: TestClient) -> dict[str, set[str]]:
    """Every sample name of /metrics after real traffic, with the labels it carries."""
    text = client_with_traffic.get("/metrics").text
    names: dict[str, set[str]] = {}
    for family in text_string_to_metric_families(text):
        for suffix in _SUFFIXES.get(family.type, ("",)):
            names.setdefault(family.name + suffix, set())
        for sample in family.samples:
            names.setdefault(sample.name, set()).update(sample.labels)
    return names


@pytest.fixture(scope="module")
def client_with_traffic(
    tmp_path_factory: pytest.TempPathFactory, detector: Any
) -> Iterator[TestClient]:
    from support import make_settings, serving

    from app.api.app import create_app
    from app.camera.store import save_profile

    folder = tmp_path_factory.mktemp("calibrations")
    save_profile(scene_profile(), folder / "scene.json")
    app = create_app(make_settings(folder), loader=lambda spec, settings: detector)
    with serving(app) as client:
        frame = encode(render_person(scene_profile(), distance_m=7.0, height_m=1.75))
        response = client.post("/estimate", content=frame, headers={"Content-Type": "image/jpeg"})
        assert response.status_code == 200 and response.json()["objects"]
        yield client


def test_every_metric_on_the_board_is_exported(
    dashboard: dict[str, Any], exported: dict[str, set[str]]
) -> None:
    used = {name for expr in _queries(dashboard) for name in _METRIC.findall(expr)}
    assert len(used) >= 8
    assert sorted(used - set(exported)) == []


def test_every_label_on_the_board_is_on_its_metric(
    dashboard: dict[str, Any], exported: dict[str, set[str]]
) -> None:
    checked = 0
    for expr in _queries(dashboard):
        for name, matchers in _SELECTOR.findall(expr):
            for label in re.findall(r"([a-z_]+)\s*=~?", matchers):
                if not exported[name]:
                    continue  # no sample yet (no frame dropped): its labels are not shown
                assert label in exported[name], f"{name} has no label {label!r}: {expr}"
                checked += 1
        for labels, name in _BY.findall(expr):
            for label in (s.strip() for s in labels.split(",")):
                if label != "le" and exported[name]:
                    assert label in exported[name], f"{name} has no label {label!r}: {expr}"
                    checked += 1
    assert checked >= 10


def test_the_board_covers_what_an_operator_asked_for(dashboard: dict[str, Any]) -> None:
    exprs = " ".join(_queries(dashboard))
    for needed in ("mohe_frames_processed_total", "mohe_frames_dropped_total",
                   "histogram_quantile(0.5", "histogram_quantile(0.95",
                   "mohe_frame_duration_seconds_bucket", "mohe_objects_measured_total",
                   "mohe_object_height_meters_bucket"):
        assert needed in exprs
    assert any(p["type"] == "heatmap" for p in dashboard["panels"])


def test_compose_provisions_grafana_with_the_board(dashboard: dict[str, Any]) -> None:
    from support import REPO

    compose = yaml.safe_load((REPO / "docker-compose.yml").read_text())
    grafana = compose["services"]["grafana"]
    assert "prometheus" in grafana["depends_on"]
    # container path -> repository folder
    by_target = {v.split(":")[1]: REPO / v.split(":")[0] for v in grafana["volumes"]}
    provisioning = by_target["/etc/grafana/provisioning"]
    sources = yaml.safe_load(
        (provisioning / "datasources" / "prometheus.yml").read_text()
    )["datasources"]
    uid = sources[0]["uid"]
    assert sources[0]["url"] == "http://prometheus:9090"
    assert {p["datasource"]["uid"] for p in dashboard["panels"]} == {uid}
    providers = yaml.safe_load((provisioning / "dashboards" / "mohe.yml").read_text())["providers"]
    assert (by_target[providers[0]["options"]["path"]] / "mohe-fleet.json").is_file()

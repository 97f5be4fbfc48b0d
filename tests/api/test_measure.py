"""POST /measure and `mohe estimate --points`: clicked head/foot pairs, no detector."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from scenes import scene_profile

from app.camera.store import save_profile
from app.cli import main
from app.pipeline.objects import MEASUREMENT_KEYS
from app.schemas import MeasureResponse


@pytest.fixture(scope="module")
def client(module_client: TestClient) -> TestClient:
    """The tests here only measure clicked points: one app serves them all."""
    return module_client


def _pair(distance_m: float, height_m: float, lateral_m: float = 0.0) -> dict[str, list[float]]:
    """Exact pixels of a person on the scene camera's ground (1.5 m up, pitch 4°)."""
    g = scene_profile().geometry()
    assert g.pose is not None
    foot = g.pose.ground_to_camera(np.array([[lateral_m, distance_m]]))[0]
    head = foot + height_m * g.pose.up
    f, h = g.K @ foot, g.K @ head
    return {"foot_px": (f[:2] / f[2]).tolist(), "head_px": (h[:2] / h[2]).tolist()}


def test_measure_returns_heights_for_point_pairs(client: TestClient) -> None:
    body = {"points": [_pair(6.0, 1.8), _pair(12.0, 1.6, -2.0)]}
    response = client.post("/measure?camera=scene", json=body)
    assert response.status_code == 200, response.text
    result = response.json()
    assert result["camera"] == "scene" and result["method"] == "vertical"
    heights = [o["height_m"] for o in result["objects"]]
    assert heights == pytest.approx([1.8, 1.6], abs=1e-3)
    first = result["objects"][0]
    # Depth along the optical axis, pitched 4° down: 6 cos 4° + 1.5 sin 4°.
    assert first["distance_m"] == pytest.approx(6.0 * np.cos(np.radians(4)) + 1.5 * np.sin(
        np.radians(4)), abs=1e-3)
    assert first["ground_xz_m"] == pytest.approx([0.0, 6.0], abs=1e-3)
    assert first["height_sigma_calibration_m"] == 0.0  # a typed-in mount has no covariance
    assert first["height_sigma_m"] == pytest.approx(first["height_sigma_pixel_m"])


def test_measure_on_a_half_size_frame_uses_the_scaled_camera(client: TestClient) -> None:
    pair = _pair(8.0, 1.7)
    half = {k: [(c + 0.5) / 2 - 0.5 for c in v] for k, v in pair.items()}
    result = client.post("/measure?camera=scene", json={
        "points": [half], "frame": {"width": 640, "height": 360}}).json()
    assert result["objects"][0]["height_m"] == pytest.approx(1.7, abs=2e-3)


def test_measure_says_why_a_pair_cannot_be_measured(client: TestClient) -> None:
    above = {"foot_px": [640.0, 100.0], "head_px": [640.0, 50.0]}  # foot above the horizon
    obj = client.post("/measure?camera=scene", json={"points": [above]}).json()["objects"][0]
    assert obj["height_m"] is None and obj["reason"] == "foot_above_horizon"


@pytest.mark.parametrize(
    ("body", "where"),
    [
        ({"points": []}, "points"),
        ({"points": [{"head_px": [1, 2]}]}, "foot_px"),
        ({"points": [{"head_px": [1, "x"], "foot_px": [1, 2]}]}, "head_px"),
        ({"points": [_pair(5, 1.7)], "sigma_px": -1}, "sigma_px"),
        ({"points": [_pair(5, 1.7)], "colour": "red"}, "colour"),
    ],
)
def test_bad_bodies_are_422_naming_the_field(
    client: TestClient, body: dict[str, object], where: str
) -> None:
    response = client.post("/measure?camera=scene", json=body)
    assert response.status_code == 422
    assert response.json()["error"] == "invalid_option" and where in response.json()["detail"]


def test_vertical_on_a_free_homography_is_422(client: TestClient) -> None:
    response = client.post("/measure?camera=mohe-paper-00&method=x", json={
        "points": [{"foot_px": [640, 700], "head_px": [640, 500]}], "method": "vertical"})
    assert response.status_code == 422 and "vertical" in response.json()["detail"]
    assert client.post("/measure?camera=nope", json={"points": [_pair(5, 1.7)]}).status_code == 404


def test_estimate_points_cli_takes_a_profile_path(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    profile = tmp_path / "elsewhere" / "gate.json"
    save_profile(scene_profile(), profile)
    pairs = [_pair(6.0, 1.8), _pair(10.0, 1.65, 1.0)]
    csv = tmp_path / "clicked.csv"
    csv.write_text("head_u,head_v,foot_u,foot_v\n" + "".join(
        f"{p['head_px'][0]},{p['head_px'][1]},{p['foot_px'][0]},{p['foot_px'][1]}\n"
        for p in pairs))
    assert main(["estimate", "--points", str(csv), "--camera", str(profile), "--json"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["height_m"] for r in rows] == pytest.approx([1.8, 1.65], abs=1e-3)
    assert {"height_sigma_m", "distance_m", "ground_xz_m", "reason"} <= set(rows[0])
    assert main(["estimate", "--points", str(csv), "--camera", str(tmp_path / "no.json")]) == 2
    assert "no such profile file" in capsys.readouterr().err


#: Pairs covering every kind of answer: measured, outside the ROI, foot above the horizon,
#: a head below the foot, and a far pair with a large σ.
_GOLDEN_POINTS = [
    _pair(6.0, 1.8), _pair(12.0, 1.6, -2.0), _pair(30.0, 1.75, 4.0),
    {"foot_px": [640.0, 100.0], "head_px": [640.0, 50.0]},
    {"foot_px": [5.0, 715.0], "head_px": [5.0, 600.0]},
    {"foot_px": [640.0, 500.0], "head_px": [640.0, 560.0]},
]
_GOLDEN = Path(__file__).parent / "fixtures" / "measure_response.json"


@pytest.mark.parametrize(
    ("name", "body"),
    [
        ("auto", {"points": _GOLDEN_POINTS}),
        ("sigma", {"points": _GOLDEN_POINTS, "sigma_px": 2.5, "method": "mohe"}),
        ("half_frame", {"points": _GOLDEN_POINTS[:3], "frame": {"width": 640, "height": 360}}),
    ],
)
def test_measure_response_is_unchanged_field_for_field(
    client: TestClient, name: str, body: dict[str, object]
) -> None:
    """The recorded answers, every field, value and key order (MOHE_WRITE_GOLDEN=1 records
    them anew)."""
    response = client.post("/measure?camera=scene", json=body)
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "application/json"
    got = response.json()
    recorded = json.loads(_GOLDEN.read_text()) if _GOLDEN.is_file() else {}
    if os.environ.get("MOHE_WRITE_GOLDEN") == "1":
        recorded[name] = got
        _GOLDEN.write_text(json.dumps(recorded, indent=1) + "\n")
    assert json.dumps(got) == json.dumps(recorded[name])
    assert MeasureResponse.model_validate(got).model_dump(mode="json") == got


def test_the_openapi_document_describes_every_measure_field(client: TestClient) -> None:
    schemas = client.get("/openapi.json").json()["components"]["schemas"]
    answer = client.get("/openapi.json").json()["paths"]["/measure"]["post"]["responses"]
    assert answer["200"]["content"]["application/json"]["schema"]["$ref"].endswith(
        "/MeasureResponse")
    for name in ("MeasureResponse", "MeasuredPoint"):
        fields = schemas[name]["properties"]
        undescribed = [key for key, value in fields.items() if not value.get("description")]
        assert not undescribed, f"{name}: {undescribed}"
    assert set(schemas["MeasuredPoint"]["properties"]) == set(MEASUREMENT_KEYS)

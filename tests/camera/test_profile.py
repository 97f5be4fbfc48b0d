"""Camera profiles: validation messages, canonical round trips, shipped files, compilation."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from geometry_synthetic import project
from pydantic import ValidationError

from app.camera.profile import CameraProfile
from app.camera.store import load_profile, save_profile
from app.geometry.henet import estimate_heights
from app.geometry.pose import GroundPose

CALIBRATIONS = Path(__file__).resolve().parents[2] / "calibrations"
SHIPPED = ["mohe-paper-00", "mohe-paper-01", "kitti"]


def base() -> dict[str, Any]:
    return {
        "image_size": [1280, 720],
        "intrinsics": {"fx": 1000.0, "fy": 1000.0, "cx": 640.0, "cy": 360.0},
        "distortion": {"model": "plumb_bob", "coefficients": [0.1, -0.05, 0.0, 0.0, 0.0]},
        "ground": {"mount": {"height_m": 1.5, "pitch_deg": 5.0, "roll_deg": 0.0}},
        "roi": [[0, 720], [0, 400], [1280, 400], [1280, 720]],
    }


def with_change(path: str, value: Any) -> dict[str, Any]:
    data = copy.deepcopy(base())
    *parents, last = path.split(".")
    node = data
    for key in parents:
        node = node.setdefault(key, {})
    if value is _DELETE:
        del node[last]
    else:
        node[last] = value
    return data


class _Deleted:
    """The value that removes a field (its repr names the test the same in every process)."""

    def __repr__(self) -> str:
        return "<deleted>"


_DELETE = _Deleted()
GOOD_H = [[0.0121961126, 0.000165809204, -8.29530469], [0.00100464148, -0.0667761076, 35.3378267],
          [-0.000464163373, 0.0130278405, -3.94269947]]

INVALID = [
    ("image_size", [1280, 0], "image_size.1", "0"),
    ("image_size", [1280], "image_size", "1280"),
    ("intrinsics.fx", -5.0, "intrinsics.fx", "-5"),
    ("intrinsics.fy", math.nan, "intrinsics.fy", "nan"),
    ("intrinsics.cx", math.inf, "intrinsics.cx", "inf"),
    ("intrinsics.cy", _DELETE, "intrinsics", "cy"),
    ("intrinsics.K", [[1000, 0, 640], [0, 1000, 360], [0, 0, 1]], "intrinsics", "not both"),
    ("intrinsics", {"K": [[1000, 0, 640], [0, 1000, 360]]}, "intrinsics.K", "3x3"),
    ("intrinsics", {"K": [[-1, 0, 640], [0, 1000, 360], [0, 0, 1]]}, "intrinsics.K", "fx=-1"),
    ("intrinsics", {"K": [[1, 0, 6], [0, 1, 3], [0, 1, 1]]}, "intrinsics.K", "[0, 0, 1]"),
    ("distortion.coefficients", [0.1, 0.2], "distortion", "takes 5 coefficients, got 2"),
    ("distortion.model", "fisheye", "distortion", "takes 4 coefficients, got 5"),
    ("distortion.model", "brown", "distortion.model", "brown"),
    ("distortion.coefficients", [0.1, math.nan, 0, 0, 0], "distortion.coefficients.1", "nan"),
    ("ground", {}, "ground", "exactly one"),
    ("ground.plane", [0, 1, 0, -1.5], "ground", "'mount', 'plane'"),
    ("ground", {"homography": [[1, 0, 0], [0, 1, 0], [1, 1, 0]]}, "ground.homography",
     "invertible"),
    ("ground", {"homography": [[1, 0, 0], [0, 1, 0]]}, "ground.homography", "3x3"),
    ("ground", {"homography": GOOD_H, "camera_position": [0, -20]}, "ground.homography",
     "not in front"),
    ("ground", {"homography": GOOD_H, "camera_position": [0, 1, 2]}, "ground.camera_position",
     "[0.0, 1.0, 2.0]"),
    ("ground.mount.height_m", 0.0, "ground.mount.height_m", "0"),
    ("ground.mount.pitch_deg", 95.0, "ground.mount.pitch_deg", "95"),
    ("ground.mount.pitch_deg", -60.0, "ground.mount", "does not see the ground"),
    ("ground", {"plane": [0, 0, 0, 1]}, "ground.plane", "non-zero"),
    ("ground", {"plane": [0, 1, 0, 0]}, "ground.plane", "d = 0"),
    ("ground", {"plane": [0, -1, 0, -1.5]}, "ground.plane", "does not see the ground"),
    ("ground", {"markers": [{"u": 1, "v": 2, "x": 0, "z": 1}] * 3}, "ground.markers",
     "at least 4"),
    ("ground", {"markers": [{"u": i, "v": 2 * i, "x": i, "z": i} for i in range(5)]},
     "ground.markers", "line"),
    ("ground", {"mount": {"height_m": 1.0}, "ransac_threshold_m": 0.1}, "ground",
     "markers only"),
    ("roi", [[0, 0], [10, 0]], "roi", "at least 3"),
    ("roi", [[0, 0], [10, 10], [10, 0], [0, 10]], "roi", "intersects itself"),
    ("roi", [[0, 0], [10, math.inf], [10, 0]], "roi.1.1", "inf"),
    ("classes", [], "classes", "non-empty"),
    ("confidence", 1.5, "confidence", "1.5"),
    ("sigma_px", -1.0, "sigma_px", "-1"),
    ("detector", {"input_mode": "huge"}, "detector.input_mode", "huge"),
    ("detector", {"input_size": 0}, "detector.input_size", "0"),
    ("unknown_field", 1, "unknown_field", "1"),
]


def test_base_profile_is_valid() -> None:
    profile = CameraProfile.model_validate(base())
    assert profile.geometry().default_method == "vertical"


@pytest.mark.parametrize(("path", "value", "loc", "text"), INVALID,
                         ids=[f"{p}={v!r}"[:60] for p, v, _, _ in INVALID])
def test_invalid_field_is_rejected_naming_it(path: str, value: Any, loc: str, text: str) -> None:
    with pytest.raises(ValidationError) as info:
        CameraProfile.model_validate(with_change(path, value))
    message = str(info.value)
    assert loc in message and text in message


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_profiles_round_trip_byte_for_byte(name: str, tmp_path: Path) -> None:
    source = CALIBRATIONS / f"{name}.json"
    profile = load_profile(source)
    assert profile.id == name
    save_profile(profile, tmp_path / f"{name}.json")
    assert (tmp_path / f"{name}.json").read_bytes() == source.read_bytes()
    assert profile.detector is None or profile.detector.model is None


def test_round_trip_keeps_every_form(tmp_path: Path) -> None:
    data = base()
    data["intrinsics"] = {"K": [[1000.5, 0.25, 640.0], [0.0, 999.5, 360.0], [0.0, 0.0, 1.0]]}
    data["distortion"] = {"model": "fisheye", "coefficients": [0.01, -0.002, 0.0003, 1e-05]}
    data["ground"] = {"plane": [0.0, 1.0, 0.1, -1.5]}
    data["classes"] = ["person", "car"]
    data["detector"] = {"model": "models/x.onnx", "input_mode": "native", "input_size": 640}
    data["id"] = "other-name"
    first = CameraProfile.model_validate(data)
    save_profile(first, tmp_path / "cam.json")
    again = load_profile(tmp_path / "cam.json")
    assert again == first and again.id == "other-name"
    save_profile(again, tmp_path / "cam2.json")
    assert (tmp_path / "cam2.json").read_bytes() == (tmp_path / "cam.json").read_bytes()
    text = (tmp_path / "cam.json").read_text()
    assert text.endswith("}\n") and '"id": "other-name"' in text


def test_id_defaults_to_the_file_stem_and_is_not_written(tmp_path: Path) -> None:
    (tmp_path / "gate-3.json").write_text(json.dumps(base()))
    profile = load_profile(tmp_path / "gate-3.json")
    assert profile.id == "gate-3"
    save_profile(profile, tmp_path / "gate-3.json")
    assert '"id"' not in (tmp_path / "gate-3.json").read_text()


def test_paper_profiles_use_mohe_and_kitti_uses_vertical() -> None:
    methods = {n: load_profile(CALIBRATIONS / f"{n}.json").geometry().default_method
               for n in SHIPPED}
    assert methods == {"mohe-paper-00": "mohe", "mohe-paper-01": "mohe", "kitti": "vertical"}
    kitti = load_profile(CALIBRATIONS / "kitti.json")
    assert kitti.image_size == (1242, 375) and kitti.ground.mount is not None
    assert kitti.ground.mount.height_m == 1.65
    expected_K = np.array([[721.5377, 0, 609.5593], [0, 721.5377, 172.8540], [0, 0, 1]])
    np.testing.assert_allclose(kitti.geometry().K, expected_K)


def test_geometry_is_cached_and_model_copy_revalidates() -> None:
    profile = CameraProfile.model_validate(base())
    assert profile.geometry() is profile.geometry()
    moved = profile.model_copy(update={"ground": {"mount": {"height_m": 3.0}}})
    moved_pose = moved.geometry().pose
    assert moved_pose is not None and moved_pose.height_m == 3.0
    with pytest.raises(ValidationError, match="sigma_px"):
        profile.model_copy(update={"sigma_px": -2})


def test_markers_profile_fits_both_ways_and_defaults_to_vertical() -> None:
    K = np.array([[1000.0, 0, 640], [0, 1000.0, 360], [0, 0, 1]])
    pose = GroundPose.from_mount(2.0, 10.0, 1.0)
    gx, gz = np.meshgrid(np.linspace(-3, 3, 5), np.linspace(5, 15, 5))
    ground = np.column_stack([gx.ravel(), gz.ravel()])
    pixels = project(pose.ground_to_camera(ground), K, np.zeros(5))
    data = base()
    data["distortion"] = {"model": "none", "coefficients": []}
    del data["roi"]
    data["ground"] = {"markers": [{"u": u, "v": v, "x": x, "z": z + 3.0}
                                  for (u, v), (x, z) in zip(pixels, ground, strict=True)]}
    g = CameraProfile.model_validate(data).geometry()
    assert g.default_method == "vertical" and g.pose is not None
    assert g.pose.height_m == pytest.approx(2.0, rel=1e-6)
    np.testing.assert_allclose(g.camera_position, [0.0, -3.0], atol=1e-6)
    # A 1.8 m person 10 m ahead: both methods from the one markers profile.
    foot = pose.ground_to_camera(np.array([[0.5, 10.0]]))
    head = foot + 1.8 * pose.up
    f_px, h_px = project(foot, K, np.zeros(5))[0], project(head, K, np.zeros(5))[0]
    box = np.array([[f_px[0] - 20, h_px[1], f_px[0] + 20, f_px[1]]])
    vertical = estimate_heights(box, g, sigma_px=0)
    mohe = estimate_heights(box, g, method="mohe", sigma_px=0)
    assert vertical.height_m[0] == pytest.approx(1.8, rel=2e-3)
    assert mohe.height_m[0] == pytest.approx(1.8, rel=0.02)
    assert mohe.distance_m[0] == pytest.approx(10.0, rel=1e-6)
    # Positions come back in the markers' own frame, as surveyed (z offset by 3 m there),
    # whichever method measured the height, and at any frame size.
    for est in (vertical, mohe):
        np.testing.assert_allclose(est.ground_xz_m[0], [0.5, 13.0], atol=1e-6)
    half = estimate_heights(box / 2 - 0.25, g.scaled_to(640, 360), sigma_px=0)
    np.testing.assert_allclose(half.ground_xz_m[0], [0.5, 13.0], atol=1e-6)


def test_markers_are_fitted_once_per_load(monkeypatch: pytest.MonkeyPatch) -> None:
    import app.camera.compile as compile_module

    K = np.array([[1000.0, 0, 640], [0, 1000.0, 360], [0, 0, 1]])
    pose = GroundPose.from_mount(2.0, 10.0, 0.0)
    gx, gz = np.meshgrid(np.linspace(-3, 3, 4), np.linspace(5, 15, 4))
    ground = np.column_stack([gx.ravel(), gz.ravel()])
    pixels = project(pose.ground_to_camera(ground), K, np.zeros(5))
    data = base()
    data["distortion"] = {"model": "none", "coefficients": []}
    del data["roi"]
    data["ground"] = {"markers": [{"u": u, "v": v, "x": x, "z": z}
                                  for (u, v), (x, z) in zip(pixels, ground, strict=True)]}
    calls = []
    real = compile_module.fit_markers
    monkeypatch.setattr(compile_module, "fit_markers",
                        lambda *a, **k: calls.append(1) or real(*a, **k))
    profile = CameraProfile.model_validate(data)
    profile.geometry()
    profile.geometry()
    assert len(calls) == 1


def test_save_is_atomic_and_keeps_a_backup(tmp_path: Path) -> None:
    path = tmp_path / "cam.json"
    first = CameraProfile.model_validate(base())
    assert save_profile(first, path, backup=True) is None  # nothing to keep yet
    second = first.model_copy(update={"confidence": 0.5})
    kept = save_profile(second, path, backup=True)
    assert kept == tmp_path / "cam.json.bak"
    assert load_profile(kept).confidence == 0.25
    assert load_profile(path).confidence == 0.5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cam.json", "cam.json.bak"]
    assert path.stat().st_mode & 0o777 == 0o644  # readable by a service of another user


def test_profiles_compare_by_what_they_declare_not_by_their_compiled_geometry(
    tmp_path: Path,
) -> None:
    data = {**base(), "id": "cam"}
    used, fresh = CameraProfile.model_validate(data), CameraProfile.model_validate(data)
    used.geometry()  # compiled once measured; the file it came from is unchanged
    assert used == fresh
    assert not used != fresh  # noqa: SIM202 (both operators are defined)
    path = tmp_path / "cam.json"
    save_profile(used, path)
    assert load_profile(path) == used
    assert used != fresh.model_copy(update={"confidence": 0.5})


def _ring(n: int) -> list[list[float]]:
    return [[640 + 200 * math.cos(2 * math.pi * i / n), 500 + 200 * math.sin(2 * math.pi * i / n)]
            for i in range(n)]


def test_an_roi_over_256_vertices_is_refused_at_once_wherever_it_comes_from(
    tmp_path: Path,
) -> None:
    import time

    assert len(CameraProfile.model_validate({**base(), "roi": _ring(256)}).roi or []) == 256
    path = tmp_path / "cam.json"
    path.write_text(json.dumps({**base(), "roi": _ring(3000)}))
    start = time.perf_counter()
    with pytest.raises(ValidationError, match=r"roi\n.*at most 256 items"):
        load_profile(path)
    assert time.perf_counter() - start < 1.0


@pytest.mark.parametrize(("field", "value"), [
    ("description", "d" * 2001), ("classes", ["c" * 65]), ("classes", ["person"] * 81),
    ("ground.markers", [{"u": 1, "v": 2, "x": 3, "z": 4}] * 513),
    ("detector.model", "m" * 513), ("plausibility.heights_m", {"x" * 65: [0, 1]}),
])
def test_text_and_list_fields_are_capped(field: str, value: Any) -> None:
    data = copy.deepcopy(base())
    *parents, last = field.split(".")
    node = data
    for key in parents:
        node = node.setdefault(key, {})
    if field == "ground.markers":
        data["ground"] = {"markers": value}
    else:
        node[last] = value
    with pytest.raises(ValidationError, match="at most"):
        CameraProfile.model_validate(data)


def test_history_keeps_the_latest_versions_newest_first(tmp_path: Path) -> None:
    from app.camera.store import keep_version

    path = tmp_path / "cam.json"
    profile = CameraProfile.model_validate(base())
    for i in range(8):
        save_profile(profile.model_copy(update={"description": f"v{i}"}), path, backup=True,
                     keep=3)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["cam.json", "cam.json.bak", "cam.json.bak.1", "cam.json.bak.2"]
    assert [load_profile(tmp_path / n).description for n in names[1:]] == ["v6", "v5", "v4"]
    assert keep_version(path, keep=3, move=True) == tmp_path / "cam.json.bak"
    assert not path.exists()
    assert load_profile(tmp_path / "cam.json.bak").description == "v7"
    assert keep_version(path, keep=3, move=True) is None  # nothing left to keep

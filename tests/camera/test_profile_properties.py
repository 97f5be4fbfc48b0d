"""Property tests of profile validation: whatever a field holds, a profile either loads and
compiles, or is refused with a ValidationError that names the field — never another error."""

from __future__ import annotations

import copy
import json
import math
from typing import Any

from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from app.camera.profile import CameraProfile
from app.camera.store import profile_json

BASE: dict[str, Any] = {
    "id": "prop",
    "image_size": [1280, 720],
    "intrinsics": {"fx": 1000.0, "fy": 1000.0, "cx": 640.0, "cy": 360.0},
    "distortion": {"model": "plumb_bob", "coefficients": [0.1, -0.05, 0.0, 0.0, 0.0]},
    "ground": {"mount": {"height_m": 1.5, "pitch_deg": 5.0, "roll_deg": 0.0}},
    "roi": [[0, 720], [0, 400], [1280, 400], [1280, 720]],
}

#: Where a value may be replaced; the first key of the ValidationError's location.
FIELDS = [
    ("image_size",), ("image_size", 0), ("intrinsics", "fx"), ("intrinsics", "cy"),
    ("distortion", "model"), ("distortion", "coefficients"), ("ground", "mount", "height_m"),
    ("ground", "mount", "pitch_deg"), ("ground", "plane"), ("ground", "homography"), ("roi",),
    ("confidence",), ("sigma_px",), ("classes",),
]

numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.integers(min_value=-10**6, max_value=10**6),
)
values = st.recursive(
    st.one_of(numbers, st.none(), st.booleans(), st.text(max_size=8)),
    lambda inner: st.lists(inner, max_size=6),
    max_leaves=24,
)


def _replace(data: dict[str, Any], path: tuple[Any, ...], value: Any) -> dict[str, Any]:
    out = copy.deepcopy(data)
    node: Any = out
    for key in path[:-1]:
        node = node[key]
    if path[0] == "ground" and path[1] in ("plane", "homography"):
        out["ground"] = {path[1]: value}  # exactly one ground at a time
        if path[1] == "homography":
            out["ground"]["camera_position"] = [0.0, 0.0]
        return out
    node[path[-1]] = value
    return out


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(field=st.sampled_from(FIELDS), value=values)
@example(field=("intrinsics", "cy"), value=-2.4919784421501915e+26)  # K singular in float64
@example(field=("intrinsics", "fx"), value=1e-300)
@example(field=("image_size",), value=[100001, 720])  # the focal length no longer fits
def test_any_field_value_loads_or_is_refused_by_name(field: tuple[Any, ...], value: Any) -> None:
    data = _replace(BASE, field, value)
    try:
        profile = CameraProfile.model_validate(data)
    except ValidationError as exc:
        located = {str(err["loc"][0]) for err in exc.errors() if err["loc"]}
        assert str(field[0]) in located or not located, (field, value, exc)
        assert str(field[0]) in str(exc)
        return
    geometry = profile.geometry()
    assert all(math.isfinite(v) for v in geometry.K.ravel())
    again = CameraProfile.model_validate(json.loads(profile_json(profile)))
    assert profile_json(again) == profile_json(profile)


def test_intrinsics_that_are_no_camera_of_the_image_are_refused_naming_them() -> None:
    for update in ({"cy": -2.4919784421501915e+26}, {"cx": 5000.0}, {"fx": 1e-3},
                   {"fy": 1e9}):
        data = copy.deepcopy(BASE)
        data["intrinsics"].update(update)
        try:
            CameraProfile.model_validate(data)
        except ValidationError as exc:
            assert "intrinsics" in str(exc) and "image" in str(exc), exc
        else:
            raise AssertionError(f"{update} was accepted")
    wide = copy.deepcopy(BASE)  # a principal point off-centre, even outside: a crop
    wide["intrinsics"].update({"cx": -200.0, "cy": 300.0})
    CameraProfile.model_validate(wide)


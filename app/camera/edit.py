"""One way to change a camera profile, for every editor: the CLI's ``calibrate`` commands,
the API's PUT, ROI and markers routes, and a calibration session's commit.

`apply_change` merges a change into the profile's declared fields, drops a fitted
calibration covariance the change makes stale, validates, compiles (a marker table is
fitted here) and, given a path, saves atomically with the profile's bounded history.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from app.camera.profile import CameraProfile
from app.camera.store import DEFAULT_HISTORY, save_profile
from app.core.errors import validation_detail

#: The fields a fitted calibration covariance describes: a change to any of them, without a
#: calibration of its own, leaves the covariance describing a camera that is no longer used.
CALIBRATED_FIELDS = ("image_size", "intrinsics", "distortion", "ground")


class ProfileChangeError(ValueError):
    """A change that leaves no valid profile; ``str`` names the field and the problem."""


@dataclass(frozen=True)
class Edited:
    """The changed profile, validated and compiled; ``backup``: the earlier version's file
    when it was saved over one."""

    profile: CameraProfile
    backup: Path | None = None


def apply_change(
    base: CameraProfile | Mapping[str, Any] | None, change: Mapping[str, Any], *,
    path: Path | None = None, keep: int = DEFAULT_HISTORY,
) -> Edited:
    """``base`` (a profile, its JSON object, or None for a new one) with ``change``'s fields.

    A stale ``calibration`` is dropped (`CALIBRATED_FIELDS`); a field set to None is
    removed. Raises ProfileChangeError naming the field. With ``path`` the result is written
    there atomically, the earlier file kept (``keep`` versions).
    """
    if isinstance(base, CameraProfile):
        data = base.model_dump(mode="json", exclude_none=True)
    else:
        data = dict(base or {})
    stale = any(k in change and change[k] != data.get(k) for k in CALIBRATED_FIELDS)
    if stale and "calibration" not in change:
        data.pop("calibration", None)
    for key, value in change.items():
        if value is None:
            data.pop(key, None)
        else:
            data[key] = value
    try:
        profile = CameraProfile.model_validate(data)
        profile.geometry()
    except ValidationError as exc:
        raise ProfileChangeError(validation_detail(exc)) from exc
    except ValueError as exc:
        raise ProfileChangeError(str(exc)) from exc
    backup = None if path is None else save_profile(profile, path, backup=True, keep=keep)
    return Edited(profile, backup)

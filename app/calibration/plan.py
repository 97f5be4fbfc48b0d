"""What a walk fit takes as given and what it fits: one rule for ``mohe calibrate walk`` and
``auto``, the remote calibration sessions and the web calibration page.

* Intrinsics measured with a chessboard (``--intrinsics``) are used as they are: K (any
  fx, fy, skew, principal point) and its distortion; neither f nor k1 is fitted.
* Otherwise the focal length is fitted when none is known, when the known one was itself
  fitted by an earlier walk (the profile's calibration lists ``focal_px``: it is not a
  measurement, and taking it as exact would drop its uncertainty) unless a measured lens
  distortion needs it, or when asked (``--fit-focal``, the session's ``fit_focal``: the
  old lens goes with the old focal length, k1 is fitted too).
* One radial k1 is fitted when no lens distortion is given (model ``none``) or when the
  given one was fitted by an earlier walk (the calibration lists ``k1``).

`fitted_change` is the profile change a fit makes, written alike by the CLI and a session's
commit: the mount, the calibration block, the fitted pixel noise and, when the focal length
or k1 was fitted, the intrinsics and the plumb_bob lens that go with them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from app.core.types import F64, U8

if TYPE_CHECKING:
    from app.calibration.walk import WalkFit
    from app.camera.profile import CameraProfile
    from app.geometry.camera import DistortionModel

Lens = tuple["DistortionModel", list[float]]


@dataclass(frozen=True, eq=False)
class LensPlan:
    """K: the intrinsics taken as given (None: fit the focal length, principal point at the
    centre); distortion: the lens taken as given (None: none); fit_k1: fit one radial k1."""

    K: F64 | None
    distortion: Lens | None
    fit_k1: bool

    @property
    def fits(self) -> str:
        """What is fitted besides the mount, in words (for progress and reports)."""
        parts = (["focal length"] if self.K is None else []) + (["lens k1"] if self.fit_k1
                                                                 else [])
        return ", ".join(parts) or "nothing of the lens"


def lens_plan(
    K: F64 | None,
    distortion: Lens | None,
    fitted: Sequence[str] = (),
    *,
    fit_focal: bool = False,
    measured: bool = False,
) -> LensPlan:
    """The plan (module docstring) for known intrinsics ``K`` (None: unknown) with their
    ``distortion``; ``fitted``: the parameters an earlier walk fitted (the profile's
    calibration); ``measured``: K and distortion come from a chessboard, use them as given.
    """
    if measured and K is not None:
        return LensPlan(np.asarray(K, dtype=np.float64), distortion, False)
    if fit_focal or K is None:
        # Asked to fit the focal length: the lens that went with the old one goes too.
        return LensPlan(None, None, True)
    no_lens = distortion is None or distortion[0] == "none"
    fit_k1 = no_lens or "k1" in fitted
    lens = None if fit_k1 else distortion
    # A lens given as measured needs the K it was calibrated with: f then stays.
    if "focal_px" in fitted and lens is None:
        return LensPlan(None, None, fit_k1)
    return LensPlan(np.asarray(K, dtype=np.float64), lens, fit_k1)


def profile_lens_plan(profile: CameraProfile, *, fit_focal: bool = False) -> LensPlan:
    """The plan for a camera's profile: its intrinsics and distortion, refitted where its
    calibration says an earlier walk fitted them."""
    fitted = () if profile.calibration is None else tuple(profile.calibration.parameters)
    lens: Lens = (profile.distortion.model, [float(c) for c in profile.distortion.coefficients])
    return lens_plan(profile.intrinsics.matrix(), lens, fitted, fit_focal=fit_focal)


def frame_lines(frame: U8 | None, image_size: tuple[int, int]) -> list[F64]:
    """The straight edges of ``frame`` (they constrain a fitted k1, and the plumb ones pitch
    and roll) when the frame has the camera's ``image_size`` (w, h); else none."""
    if frame is None or (frame.shape[1], frame.shape[0]) != image_size:
        return []
    from app.calibration.lines import find_straight_edges

    return find_straight_edges(frame)


def lens_section(K: F64, k1: float | None) -> dict[str, Any]:
    """The profile's intrinsics and distortion for K and a fitted k1 (None: no lens)."""
    K = np.asarray(K, dtype=np.float64)
    intrinsics: dict[str, Any] = (
        {"fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2])}
        if K[0, 1] == 0 else {"K": K.tolist()})
    coefficients = [] if k1 is None else [float(k1), 0.0, 0.0, 0.0, 0.0]
    return {"intrinsics": intrinsics,
            "distortion": {"model": "none" if k1 is None else "plumb_bob",
                           "coefficients": coefficients}}


def fitted_change(fit: WalkFit, image_size: tuple[int, int], method: str) -> dict[str, Any]:
    """The profile change a fit makes (module docstring)."""
    from app.calibration.auto import calibration_record

    change: dict[str, Any] = {
        "ground": {"mount": {"height_m": round(fit.height_m, 6),
                             "pitch_deg": round(fit.pitch_deg, 6),
                             "roll_deg": round(fit.roll_deg, 6)}},
        "calibration": calibration_record(fit, method),
        "sigma_px": round(fit.sigma_px, 3),
    }
    if fit.focal_fitted or fit.k1 is not None:
        change.update(lens_section(fit.K, fit.k1))
        change["image_size"] = list(image_size)
    return change

"""What a fitted calibration knows about itself: its parameters, their covariance, a
model-error floor and the region of the image and the depths its observations covered.

`FittedCalibration` travels with a compiled camera (`CameraGeometry.calibration`);
`app.geometry.uncertainty` turns it into each object's calibration σ. Outside the covered
region a height is an extrapolation of the fitted model, so its model-error term grows
with how far outside the object stands (`extrapolation`):

    e = max(ln(d_near / d), ln(d / d_far), Δ_image / f, 0)

d the object's depth and [d_near, d_far] the covered depths (an object at 7 m of a walk
covering 8–13 m has e = ln(8/7) = 0.13), Δ_image the foot's distance, px, outside the
covered box of feet (columns and rows, undistorted) over the focal length (an angle,
so the same at any resolution). The model term of a height H is then
``H · sqrt(m² + (EXTRAPOLATION_REL · e)²)``, m the fit's own split-half floor.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from app.core.types import F64

#: The order parameters may take in a covariance; a calibration fits a prefix-free subset
#: of them (the mount always, focal length and lens k1 when fitted).
CALIBRATION_PARAMETERS: tuple[str, ...] = ("height_m", "pitch_deg", "roll_deg", "focal_px", "k1")

#: Share of a height per unit of extrapolation e (module docstring): 1.5 % of a height for
#: an object 10 % nearer or farther than every observation of the calibration.
EXTRAPOLATION_REL = 0.15


@dataclass(frozen=True)
class Coverage:
    """The feet's image box (undistorted px: u_px (lo, hi), v_px (lo, hi)) and the depth
    range depth_m (near, far), metres, a calibration's observations covered."""

    u_px: tuple[float, float]
    v_px: tuple[float, float]
    depth_m: tuple[float, float]

    def scaled(self, sx: float, sy: float) -> Coverage:
        """The same region in a frame resized by (sx, sy) (pixel centres kept)."""
        return Coverage((self.u_px[0] * sx + 0.5 * (sx - 1), self.u_px[1] * sx + 0.5 * (sx - 1)),
                        (self.v_px[0] * sy + 0.5 * (sy - 1), self.v_px[1] * sy + 0.5 * (sy - 1)),
                        self.depth_m)

    def extrapolation(self, foot_px: F64, distance_m: F64, focal_px: float) -> F64:
        """(N,) e ≥ 0 of objects whose undistorted feet (N, 2) stand at ``distance_m`` (N,):
        0 inside the covered region (module docstring). NaN distances count as inside."""
        foot = np.asarray(foot_px, dtype=np.float64).reshape(-1, 2)
        d = np.asarray(distance_m, dtype=np.float64).reshape(-1)
        near, far = max(self.depth_m[0], 1e-6), max(self.depth_m[1], 1e-6)
        with np.errstate(divide="ignore", invalid="ignore"):
            safe = np.where(np.isfinite(d) & (d > 0), d, np.sqrt(near * far))
            depth = np.maximum(np.log(near / safe), np.log(safe / far))
        du = np.maximum(self.u_px[0] - foot[:, 0], foot[:, 0] - self.u_px[1])
        dv = np.maximum(self.v_px[0] - foot[:, 1], foot[:, 1] - self.v_px[1])
        image = np.nan_to_num(np.maximum(du, dv), nan=0.0) / focal_px
        return np.asarray(np.maximum(np.maximum(depth, image), 0.0), dtype=np.float64)


@dataclass(frozen=True, eq=False)
class FittedCalibration:
    """parameters: names from `CALIBRATION_PARAMETERS` in the order of ``covariance`` (P, P)
    (m, degrees, px and OpenCV's k1); model_sigma_rel: the model-error floor, a share of a
    height; coverage: what the observations covered (None: unknown, never extrapolated)."""

    parameters: tuple[str, ...]
    covariance: F64
    model_sigma_rel: float = 0.0
    coverage: Coverage | None = None
    _index: dict[str, int] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        cov = np.asarray(self.covariance, dtype=np.float64)
        p = len(self.parameters)
        unknown = [n for n in self.parameters if n not in CALIBRATION_PARAMETERS]
        if unknown or len(set(self.parameters)) != p or self.parameters[:3] != (
                "height_m", "pitch_deg", "roll_deg"):
            raise ValueError(f"calibration parameters must be height_m, pitch_deg, roll_deg "
                             f"then any of focal_px, k1; got {list(self.parameters)}")
        if cov.shape != (p, p):
            raise ValueError(f"covariance must be {p}x{p} for {list(self.parameters)}, got "
                             f"{cov.shape}")
        object.__setattr__(self, "covariance", cov)
        object.__setattr__(self, "_index", {n: i for i, n in enumerate(self.parameters)})

    @classmethod
    def of_mount(cls, covariance: F64) -> FittedCalibration:
        """A covariance of (h, pitch, roll) or (h, pitch, roll, f) alone."""
        cov = np.asarray(covariance, dtype=np.float64)
        return cls(CALIBRATION_PARAMETERS[:cov.shape[0]], cov)

    def index(self, name: str) -> int | None:
        """The position of ``name`` in the covariance, None when not fitted."""
        return self._index.get(name)

    def scaled(self, sx: float, sy: float) -> FittedCalibration:
        """The calibration of the same camera seen in a frame resized by (sx, sy): the focal
        length in pixels scales, the mount and k1 (normalised) do not."""
        scale = np.ones(len(self.parameters))
        i = self.index("focal_px")
        if i is not None:
            scale[i] = sx
        return replace(self, covariance=self.covariance * np.outer(scale, scale),
                       coverage=None if self.coverage is None else self.coverage.scaled(sx, sy))

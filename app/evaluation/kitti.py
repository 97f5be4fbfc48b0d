"""Readers for the KITTI object and tracking layouts (calibration, labels, road planes).

Coordinates follow KITTI: labels are in the rectified camera-0 frame (x right, y down,
z forward, metres); ``image_2`` is seen by camera 2, which sits at ``X_cam2 = X_cam0 + t``
with ``t = K⁻¹ · P2[:, 3]`` (about 6 cm to the right).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import numpy.typing as npt

from app.core.types import F64, I64

# A label that marks a region nobody annotated, not an object (its height is -1).
DONT_CARE = "DontCare"


class KittiFormatError(ValueError):
    """A KITTI file that does not have the expected layout; the message names file and line."""


@dataclass(frozen=True)
class KittiCalib:
    """The projection of camera 2 (the left colour camera, ``image_2``).

    P2: (3, 4) float64 projection matrix from rectified camera-0 coordinates to image_2 pixels.
    """

    P2: F64

    @property
    def intrinsics(self) -> F64:
        """(3, 3) intrinsics of camera 2 in pixels (images are rectified: no distortion)."""
        return self.P2[:, :3].copy()

    @property
    def cam2_offset_m(self) -> F64:
        """(3,) t in metres with X_cam2 = X_cam0 + t, from P2[:, 3] = K · t."""
        return np.asarray(np.linalg.solve(self.P2[:, :3], self.P2[:, 3]), dtype=np.float64)


def read_calib(path: str | Path) -> KittiCalib:
    """Read a KITTI calibration file; both ``P2: …`` (object) and ``P2 …`` key styles parse.

    Only P2 is used (tracking files name the other matrices ``R_rect``/``Tr_velo_cam`` and
    object files ``R0_rect``/``Tr_velo_to_cam``; neither is needed to measure image_2).
    """
    path = Path(path)
    matrices: dict[str, F64] = {}
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        key = parts[0].rstrip(":")
        try:
            matrices[key] = np.array([float(v) for v in parts[1:]], dtype=np.float64)
        except ValueError as exc:
            raise KittiFormatError(f"{path}:{lineno}: {key} has a non-numeric value") from exc
    if "P2" not in matrices:
        raise KittiFormatError(f"{path}: no P2 line (keys found: {', '.join(matrices) or 'none'})")
    p2 = matrices["P2"]
    if p2.size != 12:
        raise KittiFormatError(f"{path}: P2 must have 12 values (3x4), got {p2.size}")
    return KittiCalib(P2=p2.reshape(3, 4))


@dataclass(frozen=True)
class KittiLabels:
    """Labelled objects as index-aligned arrays (N objects).

    type: KITTI class name per object ("Car", "Pedestrian", …).
    truncated: (N,) float64, 0..1 in the object split, 0/1/2 in the tracking split.
    occluded: (N,) int64, 0 visible, 1 partly, 2 largely occluded, 3 unknown.
    box_xyxy: (N, 4) float64 2D box x1 y1 x2 y2 in image_2 pixels.
    dimensions_hwl_m: (N, 3) float64 3D box height, width, length in metres.
    location_m: (N, 3) float64 bottom centre of the 3D box, rectified camera-0 frame.
    rotation_y: (N,) float64 yaw around the camera y axis, radians.
    frame: (N,) int64 frame index (the file number in the object split).
    track_id: (N,) int64 track id (-1 in the object split and for DontCare).
    """

    type: tuple[str, ...]
    truncated: F64
    occluded: I64
    box_xyxy: F64
    dimensions_hwl_m: F64
    location_m: F64
    rotation_y: F64
    frame: I64
    track_id: I64

    def __len__(self) -> int:
        return len(self.type)

    def __getitem__(self, mask: npt.NDArray[np.bool_]) -> KittiLabels:
        """The objects where ``mask`` (N,) bool is true."""
        kept = np.flatnonzero(mask)
        return KittiLabels(
            type=tuple(self.type[i] for i in kept),
            truncated=self.truncated[kept],
            occluded=self.occluded[kept],
            box_xyxy=self.box_xyxy[kept].reshape(-1, 4),
            dimensions_hwl_m=self.dimensions_hwl_m[kept].reshape(-1, 3),
            location_m=self.location_m[kept].reshape(-1, 3),
            rotation_y=self.rotation_y[kept],
            frame=self.frame[kept],
            track_id=self.track_id[kept],
        )

    @property
    def height_m(self) -> F64:
        """(N,) ground-truth object height in metres (the 3D box height)."""
        return self.dimensions_hwl_m[:, 0].copy()

    @property
    def clean(self) -> npt.NDArray[np.bool_]:
        """(N,) objects fit for scoring: not truncated and at most partly occluded.

        ``truncated == 0`` is the same rule in both splits: the object split's 0.00 and the
        tracking split's integer level 0 both mean "fully inside the image".
        """
        return np.asarray((self.truncated == 0) & (self.occluded <= 1), dtype=np.bool_)

    def objects(self) -> KittiLabels:
        """All labels except DontCare regions (which are not objects and have no height)."""
        return self[np.array([t != DONT_CARE for t in self.type], dtype=np.bool_)]

    def in_frame(self, frame: int) -> KittiLabels:
        """The labels of one frame."""
        return self[self.frame == frame]

    def distance_m(self, cam2_offset_m: F64) -> F64:
        """(N,) depth in metres of each object's bottom centre along camera 2's optical axis.

        z in camera-2 coordinates (X_cam2 = X_cam0 + t), the quantity
        ``HeightEstimates.distance_m`` reports for the foot point. The foot point (the 2D
        box's bottom middle) lies on the object's near side, so for long objects the
        estimated depth is expected to fall short of this by up to half their length.
        """
        return np.asarray(self.location_m[:, 2] + cam2_offset_m[2], dtype=np.float64)


_OBJECT_FIELDS = 15  # type truncated occluded alpha x1 y1 x2 y2 h w l x y z rotation_y


def _parse_label_rows(rows: list[list[str]], path: Path) -> KittiLabels:
    """Label rows that start at ``type`` (the 15 KITTI object fields) -> KittiLabels."""
    n = len(rows)
    try:
        numbers = np.array(
            [[float(v) for v in row[1:_OBJECT_FIELDS]] for row in rows], dtype=np.float64
        ).reshape(n, _OBJECT_FIELDS - 1)
    except ValueError as exc:
        raise KittiFormatError(f"{path}: a label line has a non-numeric field ({exc})") from exc
    return KittiLabels(
        type=tuple(row[0] for row in rows),
        truncated=numbers[:, 0].copy(),
        occluded=numbers[:, 1].astype(np.int64),
        box_xyxy=numbers[:, 3:7].copy(),
        dimensions_hwl_m=numbers[:, 7:10].copy(),
        location_m=numbers[:, 10:13].copy(),
        rotation_y=numbers[:, 13].copy(),
        frame=np.zeros(n, np.int64),
        track_id=np.full(n, -1, np.int64),
    )


def _label_rows(path: Path, min_fields: int) -> list[list[str]]:
    """Whitespace-split non-empty lines; a line with fewer than ``min_fields`` is an error."""
    rows: list[list[str]] = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) < min_fields:
            raise KittiFormatError(
                f"{path}:{lineno}: a label needs {min_fields} fields, got {len(parts)}"
            )
        rows.append(parts)
    return rows


def read_object_labels(path: str | Path, frame: int | None = None) -> KittiLabels:
    """Read one ``label_2/NNNNNN.txt`` file; ``frame`` defaults to the number in its name."""
    path = Path(path)
    labels = _parse_label_rows(_label_rows(path, _OBJECT_FIELDS), path)
    index = int(path.stem) if frame is None else frame
    return replace(labels, frame=np.full(len(labels), index, np.int64))


def read_tracking_labels(path: str | Path) -> KittiLabels:
    """Read one ``label_02/SSSS.txt`` file: ``frame track_id`` then the 15 object fields."""
    path = Path(path)
    rows = _label_rows(path, _OBJECT_FIELDS + 2)
    try:
        ids = np.array([[int(row[0]), int(row[1])] for row in rows], np.int64).reshape(-1, 2)
    except ValueError as exc:
        raise KittiFormatError(f"{path}: frame and track_id must be integers ({exc})") from exc
    labels = _parse_label_rows([row[2:] for row in rows], path)
    return replace(labels, frame=ids[:, 0].copy(), track_id=ids[:, 1].copy())


def read_plane(path: str | Path) -> F64:
    """Read a road plane file: the last line of four numbers ``a b c d`` -> (4,) float64.

    The plane is a·x + b·y + c·z + d = 0 in rectified camera-0 coordinates; it is returned
    scaled so that (a, b, c) has unit length and b < 0 (the normal points up, as KITTI's
    y axis points down), so ``d`` is the camera height above the road in metres.
    """
    path = Path(path)
    plane: F64 | None = None
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) != 4:
            continue
        try:
            plane = np.array([float(v) for v in parts], dtype=np.float64)
        except ValueError:
            continue  # header lines such as "WIDTH 4" are not the plane
    if plane is None:
        raise KittiFormatError(f"{path}: no line of four numbers 'a b c d' found")
    norm = float(np.linalg.norm(plane[:3]))
    if norm == 0.0:
        raise KittiFormatError(f"{path}: plane normal (a, b, c) is zero")
    plane = plane / norm
    return np.asarray(-plane if plane[1] > 0 else plane, dtype=np.float64)


def plane_in_cam2(plane_cam0: F64, cam2_offset_m: F64) -> F64:
    """Move a plane (4,) from camera-0 to camera-2 coordinates.

    With X_cam2 = X_cam0 + t the normal n is unchanged and d₂ = d − n·t.
    """
    n = plane_cam0[:3]
    return np.concatenate([n, [plane_cam0[3] - float(n @ cam2_offset_m)]])


def png_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of a PNG from its header, without decoding the image."""
    from app.core.errors import ImageError
    from app.pipeline.decode import header_size, sniff_format

    path = Path(path)
    with path.open("rb") as handle:
        header = handle.read(24)
    try:
        if sniff_format(header) != "png":
            raise ImageError("not a PNG")
        return header_size(header, "png")
    except ImageError as exc:
        raise KittiFormatError(f"{path}: not a PNG file ({exc.detail})") from exc


def mean_plane(planes: npt.ArrayLike) -> F64:
    """(4,) average of planes (K, 4): mean unit normal (renormalised) and mean d."""
    p = np.asarray(planes, dtype=np.float64).reshape(-1, 4)
    if p.shape[0] == 0:
        raise ValueError("mean_plane needs at least one plane")
    normals = p[:, :3] / np.linalg.norm(p[:, :3], axis=1, keepdims=True)
    d = p[:, 3] / np.linalg.norm(p[:, :3], axis=1)
    normal = normals.mean(axis=0)
    scale = float(np.linalg.norm(normal))
    return np.concatenate([normal / scale, [d.mean() / scale]])


def fit_label_plane(labels: KittiLabels) -> F64:
    """(4,) least-squares road plane y = α·x + β·z + γ through the labels' bottom centres.

    Uses the ground truth, so it is only fit for geometry-only upper bounds, never for a
    run that pretends to be what a user without labels would get. Needs ≥ 3 objects.
    """
    xyz = labels.location_m
    if xyz.shape[0] < 3:
        raise ValueError(f"fit_label_plane needs at least 3 labelled objects, got {xyz.shape[0]}")
    A = np.column_stack([xyz[:, 0], xyz[:, 2], np.ones(xyz.shape[0])])
    (alpha, beta, gamma), *_ = np.linalg.lstsq(A, xyz[:, 1], rcond=None)
    plane = np.array([alpha, -1.0, beta, gamma])
    return np.asarray(plane / np.linalg.norm(plane[:3]), dtype=np.float64)


def flat_plane(mount_height_m: float) -> F64:
    """(4,) a level road ``mount_height_m`` below camera 0: y = h, i.e. [0, -1, 0, h]."""
    if not mount_height_m > 0:
        raise ValueError(f"mount height must be > 0 m, got {mount_height_m}")
    return np.array([0.0, -1.0, 0.0, float(mount_height_m)])

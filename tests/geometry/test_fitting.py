"""Ground fits: normalised DLT, RANSAC in metres, PnP pose, poses from mount and plane."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from geometry_synthetic import project

from app.geometry.camera import apply_homography
from app.geometry.fitting import (
    check_marker_layout,
    fit_homography_ransac,
    fit_markers,
    hartley_normalisation,
    homography_transfer_error,
)
from app.geometry.pose import GroundPose

K = np.array([[2000.0, 0, 960], [0, 2000.0, 540], [0, 0, 1]])


def grid(xs: tuple[float, float], zs: tuple[float, float], n: int) -> np.ndarray:
    gx, gz = np.meshgrid(np.linspace(*xs, n), np.linspace(*zs, n))
    return np.column_stack([gx.ravel(), gz.ravel()])


def ground_to_pixels(pose: GroundPose, ground: np.ndarray) -> np.ndarray:
    m = apply_homography(np.asarray(np.linalg.inv(pose.image_to_ground(K)), float), ground)
    out: np.ndarray = m[:, :2] / m[:, 2:]
    return out


def test_hartley_normalisation_centres_and_scales() -> None:
    pts = np.random.default_rng(0).uniform(0, 1000, (50, 2))
    T, n = hartley_normalisation(pts)
    np.testing.assert_allclose(n.mean(axis=0), 0, atol=1e-12)
    assert np.mean(np.linalg.norm(n, axis=1)) == pytest.approx(np.sqrt(2))
    np.testing.assert_allclose(np.column_stack([pts, np.ones(50)]) @ T.T[:, :2], n, atol=1e-12)


def test_fit_is_exact_without_noise() -> None:
    pose = GroundPose.from_mount(2.0, 12.0, 3.0)
    ground = grid((-3, 3), (4, 15), 5)
    pixels = ground_to_pixels(pose, ground)
    H = fit_homography_ransac(pixels, ground)
    assert H is not None
    assert homography_transfer_error(H, pixels, ground).max() < 1e-6  # a micrometre


@pytest.mark.parametrize("seed", range(5))
def test_ransac_recovers_h_from_noisy_markers_with_outliers(seed: int) -> None:
    # 36 markers over 4 m x 4 m, 3-7 m ahead of a camera 4 m up looking 40° down.
    rng = np.random.default_rng(seed)
    pose = GroundPose.from_mount(4.0, 40.0, 0.0)
    ground = grid((-2, 2), (3, 7), 6)
    pixels = ground_to_pixels(pose, ground) + rng.normal(0, 2.0, (36, 2))
    outliers = rng.choice(36, 7, replace=False)  # 20 %
    pixels[outliers] += rng.uniform(40, 120, (7, 2)) * rng.choice([-1, 1], (7, 2))
    H = fit_homography_ransac(pixels, ground, threshold_m=0.05)
    assert H is not None
    inside = grid((-2, 2), (3, 7), 25)
    err = homography_transfer_error(H, ground_to_pixels(pose, inside), inside)
    assert np.sqrt(np.mean(err**2)) < 0.01  # RMS over the marker area
    assert err.max() < 0.025
    # The normalisation matters: OpenCV on raw pixels and metres does no better.
    H_cv, _ = cv2.findHomography(pixels, ground, cv2.RANSAC, 0.05)
    inside_px = ground_to_pixels(pose, inside)
    err_cv = homography_transfer_error(np.asarray(H_cv, float), inside_px, inside)
    assert np.sqrt(np.mean(err**2)) <= 1.05 * np.sqrt(np.mean(err_cv**2))


@pytest.mark.parametrize(
    ("points", "message"),
    [
        (np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), "at least 4"),
        (np.column_stack([np.arange(6.0), 2 * np.arange(6.0)]), "line"),
        (np.array([[0, 0], [1, 0], [0, 1], [np.nan, 1]]), "finite"),
    ],
)
def test_marker_layout_refused(points: np.ndarray, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        check_marker_layout(points, "markers")


def test_markers_fit_both_ways_with_residuals() -> None:
    rng = np.random.default_rng(7)
    pose = GroundPose.from_mount(3.0, 25.0, -2.0)
    dist = np.array([0.1, -0.02, 0.0, 0.0, 0.0])
    ground = grid((-2.5, 2.5), (4, 10), 5)
    # Markers in a frame shifted from the camera: origin 1 m left and 2 m ahead.
    frame_xz = ground - [-1.0, 2.0]
    pixels = project(pose.ground_to_camera(ground), K, dist) + rng.normal(0, 0.5, (25, 2))
    pixels[3] += [80.0, -60.0]
    fit = fit_markers(pixels, frame_xz, K, "plumb_bob", dist, threshold_m=0.1, threshold_px=4)
    for part in (fit.homography, fit.pose):
        assert not part.inliers[3] and part.inliers.sum() == 24
        assert part.ground_residual_m[3] > 0.2 and part.image_residual_px[3] > 50
        assert np.median(part.ground_residual_m[part.inliers]) < 0.02
        assert np.median(part.image_residual_px[part.inliers]) < 1.0
    assert fit.pose.ground.height_m == pytest.approx(3.0, abs=0.02)
    assert fit.pose.ground.pitch_deg == pytest.approx(25.0, abs=0.2)
    assert fit.pose.ground.roll_deg == pytest.approx(-2.0, abs=0.2)
    np.testing.assert_allclose(fit.pose.camera_xz_m, [1.0, -2.0], atol=0.03)


def test_mirrored_marker_axes_are_refused() -> None:
    pose = GroundPose.from_mount(3.0, 25.0, 0.0)
    ground = grid((-2.5, 2.5), (4, 10), 4)
    pixels = ground_to_pixels(pose, ground)
    with pytest.raises(ValueError, match="mirrored"):
        fit_markers(pixels, ground * [-1, 1], K, "none", np.zeros(0))


def test_plane_and_mount_give_the_same_pose() -> None:
    mount = GroundPose.from_mount(1.7, 8.0, 3.0)
    plane = GroundPose.from_plane(np.array([*(-2.5 * mount.up), -2.5 * 1.7]))
    np.testing.assert_allclose(plane.up, mount.up, atol=1e-12)
    assert plane.height_m == pytest.approx(1.7)
    assert (mount.pitch_deg, mount.roll_deg) == pytest.approx((8.0, 3.0))
    level = GroundPose.from_plane(np.array([0.0, 1.0, 0.0, -1.65]))  # y = 1.65 m below
    np.testing.assert_allclose(level.up, [0, -1, 0], atol=1e-12)
    assert level.height_m == pytest.approx(1.65)

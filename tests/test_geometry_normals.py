"""Normals from organised depth, DMG6D normal-angle image (Eq. 1), multi-scale hole filling."""
import numpy as np
import pytest

from cellpose6d.errors import InputError
from cellpose6d.geometry.normals import (depth_to_normal_angle_image, fill_depth_holes, normal_angle_image,
                                         normal_angles, normals_from_depth)
from cellpose6d.types import CameraIntrinsics

K = CameraIntrinsics(300.0, 310.0, 40.0, 30.0, 80, 60)


def plane_depth(n, p0, K=K):
    """z-depth of the plane {p : n.p = n.p0} seen through every pixel."""
    v, u = np.mgrid[0:K.height, 0:K.width]
    r = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u, float)], -1)
    return (np.dot(n, p0) / (r @ n)).astype(np.float64)


def test_normals_of_tilted_plane_equal_plane_normal():
    n = np.array([0.3, -0.2, -0.9])
    n /= np.linalg.norm(n)  # faces the camera (n.p < 0)
    d = plane_depth(n, [0, 0, 0.7])
    N = normals_from_depth(d, K)
    assert N.dtype == np.float32 and N.shape == (60, 80, 3)
    np.testing.assert_allclose(N.reshape(-1, 3), np.broadcast_to(n, (60 * 80, 3)), atol=1e-5)
    # the same plane with the normal given the other way round still yields a camera-facing normal
    np.testing.assert_allclose(normals_from_depth(plane_depth(-n, [0, 0, 0.7]), K)[5, 5], n, atol=1e-5)


def test_crop_intrinsics_match_full_image():
    n = np.array([0.2, 0.3, -0.9])
    n /= np.linalg.norm(n)
    d = plane_depth(n, [0, 0, 0.7])
    full = normals_from_depth(d, K, step=2)
    u0, v0 = 50, 35  # crop whose principal point (40, 30) lies outside it
    crop = normals_from_depth(d[v0:v0 + 20, u0:u0 + 25], (K.fx, K.fy, K.cx - u0, K.cy - v0), step=2)
    np.testing.assert_allclose(crop[2:-2, 2:-2], full[v0 + 2:v0 + 18, u0 + 2:u0 + 23], atol=1e-6)
    Km = np.array([[K.fx, 0, K.cx - u0], [0, K.fy, K.cy - v0], [0, 0, 1]])
    np.testing.assert_array_equal(normals_from_depth(d[v0:v0 + 20, u0:u0 + 25], Km, step=2), crop)


def test_missing_depth_and_discontinuities():
    d = np.full((60, 80), 0.8)
    d[:, 40:] = 0.5  # step: two fronto-parallel planes
    d[10, 10] = 0.0
    N = normals_from_depth(d, K)
    assert np.all(N[10, 10] == 0)  # no depth -> no normal
    # one-sided differences keep edge pixels on their own plane (not blurred across the step)
    np.testing.assert_allclose(N[30, 39], [0, 0, -1], atol=1e-6)
    np.testing.assert_allclose(N[30, 40], [0, 0, -1], atol=1e-6)
    # neighbours of the hole still have normals
    np.testing.assert_allclose(N[10, 11], [0, 0, -1], atol=1e-6)
    iso = np.zeros((60, 80))
    iso[20, 20] = 1.0  # isolated pixel: no tangent
    assert np.all(normals_from_depth(iso, K) == 0)


def test_normal_angle_image_fronto_parallel_hand_computed():
    img = depth_to_normal_angle_image(np.full((60, 80), 0.9, np.float32), K)
    assert img.dtype == np.uint8 and img.shape == (60, 80, 3)
    # n = (0, 0, -1): angles (90, 90, 180) deg -> 127.5 rounds half up to 128, 255
    assert np.all(img == np.array([128, 128, 255], np.uint8))


def test_normal_angle_image_tilted_plane_hand_computed():
    n = np.array([0.5, 0.0, -np.sqrt(3) / 2])  # 60 deg to x, 90 to y, 150 to z
    img = depth_to_normal_angle_image(plane_depth(n, [0, 0, 0.6]), K, fill_holes=False)
    expected = [round(60 / 180 * 255), 128, round(150 / 180 * 255)]  # [85, 128, 213]
    assert img[30, 40].tolist() == expected
    assert np.all(img[1:-1, 1:-1] == np.array(expected, np.uint8))
    np.testing.assert_allclose(normal_angles(n[None])[0], np.deg2rad([60, 90, 150]), atol=1e-6)


def test_normal_angle_image_invalid_is_zero():
    N = np.zeros((4, 5, 3), np.float32)
    N[1, 1] = [0, 0, -1]
    img = normal_angle_image(N)
    assert img[1, 1].tolist() == [128, 128, 255]
    assert img.sum() == 128 + 128 + 255


def test_hole_filling_fills_and_keeps_valid_pixels():
    rng = np.random.default_rng(0)
    d = (0.7 + 0.01 * rng.standard_normal((60, 80))).astype(np.float32)
    holes = rng.random((60, 80)) < 0.2
    holes[20:27, 30:37] = True  # a 7x7 hole
    dh = d.copy()
    dh[holes] = 0
    f = fill_depth_holes(dh)
    assert f.dtype == np.float32
    assert np.all(f > 0)
    np.testing.assert_array_equal(f[~holes], dh[~holes])  # measured pixels bit-identical
    assert np.abs(f[holes] - 0.7).max() < 0.05


def test_hole_filling_constant_plane_is_exact_and_big_holes_stay():
    d = np.full((60, 80), 0.5, np.float32)
    d[10:13, 10:13] = 0
    d[30:60, 0:80] = 0  # huge hole: 30 rows, wider than the largest kernel reaches
    f = fill_depth_holes(d, kernel_sizes=(3, 5))
    np.testing.assert_array_equal(f[10:13, 10:13], 0.5)
    assert np.all(f[40:, :] == 0)  # beyond the reach of a 5x5 window after two scales
    assert np.all(f[30, :] == 0.5)  # the hole border is filled


def test_hole_filling_modes_and_mask():
    d = np.zeros((1, 7), np.float64)
    d[0, :3] = 0.5  # near surface on the left
    d[0, 4:] = 0.9  # far surface on the right, one missing pixel between
    assert fill_depth_holes(d, (3,), mode="nearest")[0, 3] == 0.5
    assert fill_depth_holes(d, (3,), mode="farthest")[0, 3] == 0.9
    assert np.isclose(fill_depth_holes(d, (3,), mode="mean")[0, 3], 0.7)
    mask = np.zeros((1, 7), bool)
    assert fill_depth_holes(d, (3,), mask=mask)[0, 3] == 0.0


def test_bad_inputs():
    with pytest.raises(InputError):
        normals_from_depth(np.zeros((10, 10)), K)  # size mismatch
    with pytest.raises(InputError):
        fill_depth_holes(np.full((4, 4), np.nan))
    with pytest.raises(InputError):
        fill_depth_holes(np.zeros((4, 4), np.uint16))
    with pytest.raises(InputError):
        fill_depth_holes(np.zeros((4, 4)), kernel_sizes=(4,))

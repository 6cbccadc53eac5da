"""Rotation conversions: round trips, hand-worked values, torch/numpy agreement."""
import numpy as np
import pytest
import torch

from cellpose6d.errors import InputError
from cellpose6d.geometry import rotations as rot


def test_quat_matrix_roundtrip_and_canonical_sign():
    R = rot.random_rotations(200, seed=1)
    q = rot.matrix_to_quat(R)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(rot.quat_to_matrix(q), R, atol=1e-12)
    # -q is the same rotation
    np.testing.assert_allclose(rot.quat_to_matrix(-q), R, atol=1e-12)


def test_quat_hand_values_and_180deg():
    # 90 deg about z: (cos45, 0, 0, sin45)
    q = np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    np.testing.assert_allclose(rot.quat_to_matrix(q), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    # 180 deg rotations (w = 0) are the hard case for trace-based formulas
    for axis in np.eye(3):
        R = rot.rotation_about_axis(axis, np.pi)
        q = rot.matrix_to_quat(R)
        np.testing.assert_allclose(np.abs(q[1:]), np.abs(axis), atol=1e-12)
        np.testing.assert_allclose(rot.quat_to_matrix(q), R, atol=1e-12)


def test_quat_multiply_composes():
    R1, R2 = rot.random_rotations(2, seed=3)
    q = rot.quat_multiply(rot.matrix_to_quat(R1), rot.matrix_to_quat(R2))
    np.testing.assert_allclose(rot.quat_to_matrix(q), R1 @ R2, atol=1e-12)


def test_axis_angle_roundtrip_incl_small_and_pi():
    rng = np.random.default_rng(0)
    axes = rng.standard_normal((100, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    ang = np.concatenate([rng.uniform(0, np.pi - 1e-3, 97), [0.0, 1e-10, 1e-5]])
    v = axes * ang[:, None]
    R = rot.axis_angle_to_matrix(v)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(rot.matrix_to_axis_angle(R), v, atol=1e-9)
    np.testing.assert_allclose(rot.geodesic_angle(np.eye(3), R), ang, atol=1e-9)
    Rpi = rot.axis_angle_to_matrix([0, np.pi, 0])
    v_pi = rot.matrix_to_axis_angle(Rpi)
    assert np.isclose(np.linalg.norm(v_pi), np.pi)
    np.testing.assert_allclose(rot.axis_angle_to_matrix(v_pi), Rpi, atol=1e-12)


def test_rot6d_roundtrip_and_gram_schmidt():
    R = rot.random_rotations(50, seed=2)
    np.testing.assert_allclose(rot.rot6d_to_matrix(rot.matrix_to_rot6d(R)), R, atol=1e-12)
    # columns 0/1 convention: a scaled, skewed 6-vector gives column 0 = normalised a1
    x = np.array([2.0, 0, 0, 1.0, 3.0, 0])
    np.testing.assert_allclose(rot.rot6d_to_matrix(x), np.eye(3), atol=1e-12)
    with pytest.raises(InputError):
        rot.rot6d_to_matrix([1, 0, 0, 2, 0, 0])


def test_geodesic_angle_known_and_symmetric():
    R = rot.rotation_about_axis([1, 1, 0], 0.3)
    assert np.isclose(rot.geodesic_angle(np.eye(3), R), 0.3)
    assert np.isclose(rot.geodesic_angle(R, np.eye(3)), 0.3)
    assert np.isclose(rot.geodesic_angle(np.eye(3), rot.rotation_about_axis([0, 0, 1], np.pi)), np.pi)
    assert rot.geodesic_angle(R, R) < 1e-12


def test_perturbations_have_exact_magnitude_and_are_seeded():
    R = rot.random_rotations(20, seed=5)
    Rp = rot.perturb_rotation(R, np.deg2rad(30), seed=7)
    np.testing.assert_allclose(rot.geodesic_angle(R, Rp), np.deg2rad(30), atol=1e-10)
    np.testing.assert_allclose(rot.perturb_rotation(R, 0.5, seed=7), rot.perturb_rotation(R, 0.5, seed=7))
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.2, 0.9]
    Tp = rot.perturb_pose(T, np.deg2rad(10), 0.02, seed=1)
    assert np.isclose(rot.geodesic_angle(T[:3, :3], Tp[:3, :3]), np.deg2rad(10))
    assert np.isclose(np.linalg.norm(Tp[:3, 3] - T[:3, 3]), 0.02)
    np.testing.assert_allclose(Tp[3], [0, 0, 0, 1])


def test_random_rotations_are_uniform_ish():
    R = rot.random_rotations(4000, seed=0)
    # Uniform on SO(3): E[R] = 0 and the angle density is (1 - cos t) / pi, mean angle pi/2 + 2/pi.
    assert np.abs(R.mean(0)).max() < 0.05
    assert abs(rot.geodesic_angle(np.eye(3), R).mean() - (np.pi / 2 + 2 / np.pi)) < 0.03


def test_project_to_so3():
    R = rot.random_rotations(5, seed=4)
    M = R + 1e-3 * np.random.default_rng(0).standard_normal(R.shape)
    P = rot.project_to_so3(M)
    np.testing.assert_allclose(np.linalg.det(P), 1.0, atol=1e-12)
    assert np.abs(P - R).max() < 5e-3


def test_torch_variants_match_numpy_and_have_gradients():
    R = rot.random_rotations(30, seed=9)
    q = rot.matrix_to_quat(R)
    Rt = torch.from_numpy(R)
    np.testing.assert_allclose(rot.quat_to_matrix_torch(torch.from_numpy(q)).numpy(), R, atol=1e-12)
    np.testing.assert_allclose(rot.matrix_to_quat_torch(Rt).numpy(), q, atol=1e-12)
    x6 = rot.matrix_to_rot6d(R)
    np.testing.assert_allclose(rot.matrix_to_rot6d_torch(Rt).numpy(), x6, atol=1e-12)
    np.testing.assert_allclose(rot.rot6d_to_matrix_torch(torch.from_numpy(x6)).numpy(), R, atol=1e-12)
    ang = rot.geodesic_angle_torch(Rt[:-1], Rt[1:]).numpy()
    np.testing.assert_allclose(ang, rot.geodesic_angle(R[:-1], R[1:]), atol=1e-12)
    # gradients flow from 6D and quaternion through to an angle loss
    x = torch.randn(4, 6, dtype=torch.float64, requires_grad=True)
    qq = torch.randn(4, 4, dtype=torch.float64, requires_grad=True)
    loss = rot.geodesic_angle_torch(rot.rot6d_to_matrix_torch(x), rot.quat_to_matrix_torch(qq)).sum()
    loss.backward()
    assert torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
    assert torch.isfinite(qq.grad).all() and qq.grad.abs().sum() > 0


def test_bad_inputs_raise():
    with pytest.raises(InputError):
        rot.quat_to_matrix([0, 0, 0, 0])
    with pytest.raises(InputError):
        rot.quat_to_matrix([1, 0, 0])
    with pytest.raises(InputError):
        rot.axis_angle_to_matrix([np.nan, 0, 0])

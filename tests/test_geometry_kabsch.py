"""Weighted Kabsch / Umeyama (DMG6D Eq. 7), numpy and torch."""
import numpy as np
import pytest
import torch

from cellpose6d.errors import InputError
from cellpose6d.geometry.kabsch import kabsch, kabsch_pose, kabsch_torch, umeyama
from cellpose6d.geometry.rotations import geodesic_angle, random_rotations


def _problem(n=50, seed=0, noise=0.0, scale=1.0):
    rng = np.random.default_rng(seed)
    src = rng.uniform(-0.05, 0.05, (n, 3))
    R = random_rotations(1, seed=seed)[0]
    t = rng.uniform(-0.2, 0.2, 3) + [0, 0, 0.8]
    dst = scale * src @ R.T + t + noise * rng.standard_normal((n, 3))
    return src, dst, R, t


def test_exact_recovery():
    src, dst, R, t = _problem()
    Re, te = kabsch(src, dst)
    np.testing.assert_allclose(Re, R, atol=1e-10)
    np.testing.assert_allclose(te, t, atol=1e-10)
    T = kabsch_pose(src, dst)
    np.testing.assert_allclose(T[:3, :3], R, atol=1e-10)
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])


def test_recovery_with_noise():
    src, dst, R, t = _problem(n=400, seed=1, noise=0.001)
    Re, te = kabsch(src, dst)
    assert np.degrees(geodesic_angle(Re, R)) < 1.0
    assert np.linalg.norm(te - t) < 1e-3


def test_zero_weight_outliers_are_ignored():
    src, dst, R, t = _problem(n=30, seed=2)
    dst_bad = dst.copy()
    dst_bad[:10] += np.random.default_rng(3).uniform(-1, 1, (10, 3))  # gross outliers
    w = np.ones(30)
    w[:10] = 0.0
    Re, te = kabsch(src, dst_bad, w)
    np.testing.assert_allclose(Re, R, atol=1e-10)
    np.testing.assert_allclose(te, t, atol=1e-10)
    Ru, _ = kabsch(src, dst_bad)  # unweighted is pulled away
    assert geodesic_angle(Ru, R) > 1e-3


def test_weights_minimise_weighted_residual():
    src, dst, _, _ = _problem(n=40, seed=4, noise=0.01)
    w = np.random.default_rng(5).uniform(0.1, 2.0, 40)
    Re, te = kabsch(src, dst, w)

    def cost(Rx, tx):
        return np.sum(w * np.sum((dst - src @ Rx.T - tx) ** 2, 1))

    c0 = cost(Re, te)
    from cellpose6d.geometry.rotations import perturb_rotation
    rng = np.random.default_rng(6)
    for _ in range(30):  # any small rotation/translation change increases the weighted cost
        Rp = perturb_rotation(Re, 1e-3, rng)
        assert cost(Rp, te + rng.normal(0, 1e-4, 3)) > c0
    Ru, tu = kabsch(src, dst)  # the unweighted solution is worse under these weights
    assert cost(Ru, tu) > c0


def test_reflection_is_never_returned():
    # Planar, mirror-symmetric data can make a naive SVD return det = -1.
    src = np.array([[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]])
    dst = src * [1, -1, 1]  # a reflection of the points
    Re, _ = kabsch(src, dst)
    assert np.isclose(np.linalg.det(Re), 1.0)


def test_umeyama_scale():
    src, dst, R, t = _problem(seed=7, scale=1.7)
    Re, te, s = umeyama(src, dst)
    assert np.isclose(s, 1.7)
    np.testing.assert_allclose(Re, R, atol=1e-10)
    np.testing.assert_allclose(te, t, atol=1e-10)


def test_batched_matches_loop():
    probs = [_problem(n=20, seed=s) for s in range(5)]
    src = np.stack([p[0] for p in probs])
    dst = np.stack([p[1] for p in probs])
    Rb, tb = kabsch(src, dst)
    for i, p in enumerate(probs):
        np.testing.assert_allclose(Rb[i], p[2], atol=1e-10)
        np.testing.assert_allclose(tb[i], p[3], atol=1e-10)


def test_torch_matches_numpy_and_differentiable():
    probs = [_problem(n=25, seed=s, noise=0.002) for s in range(4)]
    src = np.stack([p[0] for p in probs])
    dst = np.stack([p[1] for p in probs])
    w = np.random.default_rng(0).uniform(0.1, 1.0, (4, 25))
    Rn, tn = kabsch(src, dst, w)
    ts = torch.from_numpy(src)
    td = torch.from_numpy(dst).requires_grad_(True)
    tw = torch.from_numpy(w).requires_grad_(True)
    Rt, tt = kabsch_torch(ts, td, tw)
    np.testing.assert_allclose(Rt.detach().numpy(), Rn, atol=1e-9)
    np.testing.assert_allclose(tt.detach().numpy(), tn, atol=1e-9)
    (Rt.sum() + tt.sum()).backward()
    assert torch.isfinite(td.grad).all() and td.grad.abs().sum() > 0
    assert torch.isfinite(tw.grad).all()
    _, _, s = kabsch_torch(ts, 2.0 * ts, scale=True)
    np.testing.assert_allclose(s.numpy(), 2.0, atol=1e-9)


def test_bad_input():
    with pytest.raises(InputError):
        kabsch(np.zeros((5, 3)), np.zeros((4, 3)))
    with pytest.raises(InputError):
        kabsch(np.zeros((5, 3)), np.zeros((5, 3)), np.zeros(5))
    with pytest.raises(InputError):
        kabsch(np.zeros((5, 3)), np.zeros((5, 3)), -np.ones(5))

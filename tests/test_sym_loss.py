"""The min-over-symmetries ADD loss for parts with only discrete symmetries (nn/losses.py)."""
import numpy as np
import torch

from cellpose6d.nn.losses import add_distances, min_symmetric_add, pose_confidence_loss, transform


def _rz(a: float) -> torch.Tensor:
    c, s = np.cos(a), np.sin(a)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float32)


def _rx(a: float) -> torch.Tensor:
    c, s = np.cos(a), np.sin(a)
    return torch.tensor([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]], dtype=torch.float32)


def _box_points(n: int = 600) -> torch.Tensor:
    """Surface samples of a 120 x 40 x 40 mm box (symmetric 180 deg about each axis)."""
    g = torch.Generator().manual_seed(0)
    p = (torch.rand(n, 3, generator=g) - 0.5) * torch.tensor([0.12, 0.04, 0.04])
    ax = torch.randint(0, 3, (n,), generator=g)
    half = torch.tensor([0.06, 0.02, 0.02])
    sign = torch.where(torch.rand(n, generator=g) < 0.5, -1.0, 1.0)
    p[torch.arange(n), ax] = sign * half[ax]
    return p


def _syms_z180() -> torch.Tensor:
    S = torch.eye(4).repeat(2, 1, 1)
    S[1, :3, :3] = _rz(np.pi)
    return S


def test_min_symmetric_add_is_zero_at_a_symmetry_and_equals_add_elsewhere():
    x = _box_points()[None]
    R_gt, t_gt = _rx(0.3)[None], torch.tensor([[0.01, -0.02, 0.5]])
    S = _syms_z180()[None]
    # the GT turned by the symmetry: a correct pose of the part
    R_sym = R_gt @ _rz(np.pi)
    pred = transform(R_sym, t_gt, x)[:, None]
    assert float(min_symmetric_add(pred, x, R_gt, t_gt, S)[0, 0]) < 1e-6
    # a 5 mm shift, no rotation: the nearest variant is the identity, the ADD is 5 mm exactly
    pred = transform(R_gt, t_gt + torch.tensor([[0.005, 0.0, 0.0]]), x)[:, None]
    np.testing.assert_allclose(float(min_symmetric_add(pred, x, R_gt, t_gt, S)[0, 0]), 0.005, rtol=1e-5)


def test_min_symmetric_add_rejects_a_surface_overlay_that_adds_accepts():
    """A long box turned 90 deg about its long (x) axis lays its square section over itself:
    ADD-S is small, but it is no symmetry of a part whose only symmetry is 180 deg about z."""
    x = _box_points()[None]
    R_gt, t_gt = torch.eye(3)[None], torch.zeros(1, 3)
    pred = transform(_rx(np.pi / 2)[None], t_gt, x)[:, None]
    adds = float(add_distances(pred, transform(R_gt, t_gt, x), torch.tensor([True]))[0, 0])
    mins = float(min_symmetric_add(pred, x, R_gt, t_gt, _syms_z180()[None])[0, 0])
    assert adds < 0.004          # the overlay fits the surface to a few mm
    assert mins > 0.015          # but its points are far from every symmetric variant


def test_pose_confidence_loss_uses_min_sym_rows_only():
    x = _box_points(200)
    B, N = 2, 5
    model_pts = x[None].expand(B, -1, -1)
    R90 = _rx(np.pi / 2)
    out = {"R": R90.expand(B, N, 3, 3), "trans": torch.zeros(B, N, 3), "conf": torch.full((B, N), 0.5)}
    R_gt, t_gt = torch.eye(3).expand(B, 3, 3), torch.zeros(B, 3)
    sym = torch.tensor([True, True])
    S = _syms_z180()[None].expand(B, -1, -1, -1)
    _, info_adds = pose_confidence_loss(out, model_pts, R_gt, t_gt, sym, sym_T=S, min_sym=None)
    _, info_mix = pose_confidence_loss(out, model_pts, R_gt, t_gt, sym, sym_T=S, min_sym=torch.tensor([True, False]))
    np.testing.assert_allclose(info_mix["dis"][1].numpy(), info_adds["dis"][1].numpy(), rtol=1e-6)
    assert float(info_mix["dis"][0].min()) > 3 * float(info_adds["dis"][0].max())

"""Farthest point sampling: the numpy loop on CPU picks the torch loop's indices."""
import torch

from cellpose6d.nn.pointnet import farthest_point_sample


def _torch_fps(xyz: torch.Tensor, m: int) -> torch.Tensor:
    B, N, _ = xyz.shape
    D = torch.cdist(xyz, xyz)
    idx = torch.empty(B, m, dtype=torch.long)
    ar = torch.arange(B)
    far = (xyz - xyz.mean(1, keepdim=True)).pow(2).sum(-1).argmax(-1)
    dist = torch.full((B, N), float("inf"), dtype=xyz.dtype)
    for i in range(m):
        idx[:, i] = far
        dist = torch.minimum(dist, D[ar, far])
        far = dist.argmax(-1)
    return idx


def test_numpy_fps_gives_the_torch_loops_indices_ties_included():
    g = torch.Generator().manual_seed(0)
    for t in range(40):
        B, N, m = 1 + t % 4, 30 + 11 * t, 1 + (7 * t) % 64
        x = torch.randn(B, N, 3, generator=g) * 0.05
        if t % 3 == 0:
            x = torch.round(x * 40) / 40   # many equal distances
        got = farthest_point_sample(x, min(m, N - 1))
        assert got.dtype == torch.long and got.shape == (B, min(m, N - 1))
        assert torch.equal(got, _torch_fps(x, min(m, N - 1)))
        if t % 3:
            assert all(len(set(r.tolist())) == got.shape[1] for r in got)  # no point twice

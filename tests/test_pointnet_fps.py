"""Farthest point sampling and the k smallest distances: the numpy loops on the CPU pick the
torch ops' indices."""
import torch

from cellpose6d.nn.pointnet import farthest_point_sample, smallest_k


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


def test_smallest_k_gives_the_index_sets_of_a_top_k_ties_included():
    g = torch.Generator().manual_seed(1)
    for t in range(30):
        B, Q, M, k = 1 + t % 3, 5 + 3 * t, 4 + 9 * t, 1 + t % 16
        d = torch.rand(B, Q, M, generator=g)
        if t % 2 == 0:
            d = torch.round(d * 6) / 6        # many equal values across the k-th place
        got = smallest_k(d, k)
        ref = d.topk(min(k, M), dim=-1, largest=False, sorted=True).indices
        assert got.shape == ref.shape and got.dtype == torch.long
        assert torch.equal(got.sort(-1).values, ref.sort(-1).values)
        vals = d.gather(-1, got)
        assert bool((vals[..., 1:] >= vals[..., :-1]).all())          # smallest first
    # transposed (non-contiguous) input
    d = torch.rand(2, 7, 30, generator=g).transpose(1, 2)
    assert torch.equal(smallest_k(d, 3).sort(-1).values,
                       d.topk(3, dim=-1, largest=False).indices.sort(-1).values)

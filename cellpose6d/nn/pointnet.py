"""PointNet-style geometry branch with hierarchical FPS grouping (the pixel-wise fusion network, 3.1).

Per-point shared MLPs (1x1 convolutions) give the point-level features; on top, two
PointNet++-style set-abstraction levels pick centres by farthest point sampling, group each
centre's k nearest points (coordinates relative to the centre + their features), run a shared
MLP and max-pool over the group. The centre features are propagated back to every input point
by inverse-distance interpolation over the 3 nearest centres, so the fusion gets per-point
local-shape features at several scales.

Shapes: points (B, N, 3) float32 (metres, centred); features are channels-first (B, C, N).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch import nn


def farthest_point_sample(xyz: torch.Tensor, m: int) -> torch.Tensor:
    """(B, m) int64 indices of ``m`` farthest-point samples of each (N, 3) cloud in ``xyz``.

    Starts at the point farthest from the centroid (deterministic, order-independent up to
    ties). When m >= N the indices wrap around. The pairwise distances are computed once
    (N <= a few hundred here), so each of the m steps is two small tensor ops.
    """
    B, N, _ = xyz.shape
    if m >= N:
        return torch.arange(m, device=xyz.device).remainder(N).unsqueeze(0).expand(B, m).contiguous()
    with torch.no_grad():
        D = torch.cdist(xyz, xyz)
        far = (xyz - xyz.mean(1, keepdim=True)).pow(2).sum(-1).argmax(-1)
        if D.device.type == "cpu":
            # The same steps in numpy: a few microseconds each instead of torch's dispatch
            # (minimum is exact and both argmax take the first maximum: the same indices).
            Dn, f = D.numpy(), far.numpy()
            out = np.empty((B, m), np.int64)
            rows = np.arange(B)
            d = np.full((B, N), np.inf, dtype=Dn.dtype)
            for i in range(m):
                out[:, i] = f
                np.minimum(d, Dn[rows, f], out=d)
                f = d.argmax(-1)
            return torch.from_numpy(out)
        idx = torch.empty(B, m, dtype=torch.long, device=xyz.device)
        ar = torch.arange(B, device=xyz.device)
        dist = torch.full((B, N), float("inf"), device=xyz.device, dtype=xyz.dtype)
        for i in range(m):
            idx[:, i] = far
            dist = torch.minimum(dist, D[ar, far])
            far = dist.argmax(-1)
    return idx


def index_points(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Gather along the point axis: x (B, N, C), idx (B, ...) -> (B, ..., C)."""
    B, N, C = x.shape
    # index_select on the flattened batch: the same values as gather with an expanded index,
    # several times faster on the CPU
    offset = (torch.arange(B, device=idx.device) * N).view(B, *([1] * (idx.ndim - 1)))
    out = x.reshape(B * N, C).index_select(0, (idx + offset).reshape(-1))
    return out.view(*idx.shape, C)


def smallest_k(d: torch.Tensor, k: int) -> torch.Tensor:
    """(..., k) int64 indices of the ``k`` smallest entries along the last axis of ``d``: the
    index set of ``d.topk(k, largest=False)``, smallest first.

    On the CPU, ``k`` passes of numpy's row-wise argmin, each taking the found entry out: for
    the k <= 16 of these layers several times faster than torch's top-k. Where values tie
    across the k-th place, which of them a top-k keeps is up to its selection algorithm; those
    rows (rare on real points) are taken from torch's top-k itself, so the neighbour sets are
    exactly the ones the networks were trained and measured with."""
    k = min(int(k), d.shape[-1])
    if d.device.type != "cpu":
        return d.topk(k, dim=-1, largest=False, sorted=True).indices
    M = d.shape[-1]
    work = np.array(d.detach().numpy(), copy=True, order="C").reshape(-1, M)
    rows = np.arange(work.shape[0])
    out = np.empty((work.shape[0], k), np.int64)
    for i in range(k):
        j = work.argmin(1)
        out[:, i] = j
        if i + 1 < k or k < M:
            last = work[rows, j]
            work[rows, j] = np.inf
    if k < M:
        tied = np.flatnonzero(work.min(1) == last)
        if len(tied):
            flat = d.detach().reshape(-1, M)
            out[tied] = flat[torch.from_numpy(tied)].topk(k, dim=-1, largest=False, sorted=True).indices.numpy()
    return torch.from_numpy(out.reshape(*d.shape[:-1], k))


def knn_indices(query: torch.Tensor, ref: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """k nearest ``ref`` points (B, M, 3) of each ``query`` point (B, Q, 3): (dist (B,Q,k), idx (B,Q,k)),
    nearest first (the neighbours of a top-k, :func:`smallest_k`)."""
    with torch.no_grad():
        # Exact differences (not the matrix-product form): the self-distance must be 0.
        d = torch.cdist(query, ref, compute_mode="donot_use_mm_for_euclid_dist")
        idx = smallest_k(d, k)
        return d.gather(-1, idx), idx


def shared_mlp1d(widths: Sequence[int]) -> nn.Sequential:
    """1x1 Conv1d + ReLU stack over (B, C, N) features: widths = (c_in, c1, c2, ...)."""
    layers: list[nn.Module] = []
    for a, b in zip(widths[:-1], widths[1:]):
        layers += [nn.Conv1d(int(a), int(b), 1), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class SetAbstraction(nn.Module):
    """FPS centres + kNN grouping + shared MLP + max-pool (a PointNet++ SA level).

    forward(xyz (B, N, 3), feats (B, C, N) | None) -> (centres (B, m, 3), feats (B, C_out, m)).
    """

    def __init__(self, n_centres: int, k: int, c_in: int, widths: Sequence[int]) -> None:
        super().__init__()
        self.n_centres, self.k = int(n_centres), int(k)
        layers: list[nn.Module] = []
        c = c_in + 3
        for w in widths:
            layers += [nn.Conv2d(c, int(w), 1), nn.ReLU(inplace=True)]
            c = int(w)
        self.mlp = nn.Sequential(*layers)
        self.out_channels = c

    def group(self, xyz: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(centre indices (B, m), group indices (B, m, k)) into the N points of ``xyz``."""
        cidx = farthest_point_sample(xyz, self.n_centres)
        _, gidx = knn_indices(index_points(xyz, cidx), xyz, self.k)
        return cidx, gidx

    def forward(self, xyz: torch.Tensor, feats: torch.Tensor | None, cidx: torch.Tensor | None = None,
                gidx: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``cidx``/``gidx``: the grouping of :meth:`group` when computed beforehand (the
        exported graph takes them as inputs: FPS and kNN are index searches, not layers)."""
        if cidx is None or gidx is None:
            cidx, gidx = self.group(xyz)
        centres = index_points(xyz, cidx)                              # (B, m, 3)
        rel = index_points(xyz, gidx) - centres.unsqueeze(2)          # (B, m, k, 3)
        parts = [rel]
        if feats is not None:
            parts.append(index_points(feats.transpose(1, 2), gidx))   # (B, m, k, C)
        g = torch.cat(parts, dim=-1).permute(0, 3, 1, 2)              # (B, 3 + C, m, k)
        return centres, self.mlp(g).max(dim=-1).values


def propagation_weights(xyz: torch.Tensor, centres: torch.Tensor, k: int = 3) -> torch.Tensor:
    """(B, N, m) inverse-distance weights of the ``k`` nearest centres (B, m, 3) of each point
    (B, N, 3), each row summing to 1 (a sparse matrix, dense here: m is small)."""
    with torch.no_grad():
        d = torch.cdist(xyz, centres, compute_mode="donot_use_mm_for_euclid_dist")
    return _inverse_distance_weights(d, k)


def _inverse_distance_weights(d: torch.Tensor, k: int) -> torch.Tensor:
    """:func:`propagation_weights` from the (B, N, m) point-to-centre distances."""
    idx = smallest_k(d, k)
    w = 1.0 / (d.gather(-1, idx) + 1e-8)
    w = w / w.sum(-1, keepdim=True)                                   # (B, N, k)
    return torch.zeros(d.shape, dtype=d.dtype, device=d.device).scatter_(2, idx, w)


def propagate(xyz: torch.Tensor, centres: torch.Tensor, feats: torch.Tensor, k: int = 3) -> torch.Tensor:
    """Feature propagation: interpolate centre features (B, C, m) at points (B, N, 3) by
    inverse distance over the ``k`` nearest centres -> (B, C, N). (As a sparse (N, m) weight
    matrix times the features: one batched matmul instead of a gather.)"""
    return torch.bmm(feats, propagation_weights(xyz, centres, k).to(feats.dtype).transpose(1, 2))


class PointNetGeometry(nn.Module):
    """Geometry branch: per-point MLP levels + hierarchical FPS grouping propagated back.

    Args:
        point_widths: per-point MLP widths (level 1, level 2), e.g. (32, 64).
        sa_centres / sa_k / sa_widths: centres, group size and output width of each
            set-abstraction level, e.g. (64, 16), (16, 8), (64, 64).
    forward(points (B, N, 3)) -> (level1 (B, point_widths[0], N),
                                  level2 (B, point_widths[1] + sum(sa_widths), N)).
    """

    def __init__(self, point_widths: Sequence[int] = (32, 64), sa_centres: Sequence[int] = (64, 16),
                 sa_k: Sequence[int] = (16, 8), sa_widths: Sequence[int] = (64, 64)) -> None:
        super().__init__()
        w1, w2 = int(point_widths[0]), int(point_widths[1])
        self.conv1 = shared_mlp1d((3, w1))
        self.conv2 = shared_mlp1d((w1, w2))
        self.sa = nn.ModuleList()
        c = w1
        for m, k, w in zip(sa_centres, sa_k, sa_widths):
            self.sa.append(SetAbstraction(m, k, c, (w, w)))
            c = int(w)
        self.out1 = w1
        self.out2 = w2 + sum(int(w) for w in sa_widths)

    def plan(self, points: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """The point-only part of the branch, per level: (centre indices (B, m), group indices
        (B, m, k), propagation weights (B, N, m)). Farthest point sampling and the kNN searches
        depend on the coordinates alone, so they run before the layers (and outside an
        exported graph)."""
        xyz, out = points, []
        with torch.no_grad():
            for sa in self.sa:
                cidx = farthest_point_sample(xyz, sa.n_centres)
                centres = index_points(xyz, cidx)
                d = torch.cdist(centres, xyz, compute_mode="donot_use_mm_for_euclid_dist")   # (B, m, n)
                # the first level groups the input points themselves: its point-to-centre
                # distances are the transpose (exact differences, the same values either way)
                dp = d.transpose(1, 2) if xyz is points else torch.cdist(
                    points, centres, compute_mode="donot_use_mm_for_euclid_dist")
                out.append((cidx, smallest_k(d, sa.k), _inverse_distance_weights(dp, 3)))
                xyz = centres
        return out

    def forward(self, points: torch.Tensor, plan: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """``plan``: :meth:`plan` of ``points`` when computed beforehand."""
        plan = self.plan(points) if plan is None else plan
        f1 = self.conv1(points.transpose(1, 2))
        f2 = self.conv2(f1)
        xyz, feats, levels = points, f1, [f2]
        for sa, (cidx, gidx, W) in zip(self.sa, plan):
            xyz, feats = sa(xyz, feats, cidx, gidx)
            levels.append(torch.bmm(feats, W.to(feats.dtype).transpose(1, 2)))
        return f1, torch.cat(levels, dim=1)

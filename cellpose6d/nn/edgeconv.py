"""EdgeConv on a k-nearest-neighbour graph (DGCNN), as used by C/G-AF III-B.

For point i with neighbours j in kNN(i) the edge feature is ``e_ij = f(p_i, p_j - p_i)`` and
the new point feature is ``p'_i = max_j e_ij``. The paper's geometry branch is an MLP with
layer widths {3, 64, 64, 64} on a k = 10 graph: here one EdgeConv layer per MLP stage
(3->64, 64->64, 64->64) on the static graph built once from the xyz coordinates.

All functions are batched: points (B, N, 3), features (B, N, C), neighbour indices (B, N, k).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch import nn

from ..errors import InputError


def knn_graph(points: torch.Tensor, k: int, method: str = "auto") -> torch.Tensor:
    """Indices of the k nearest neighbours of each point (the point itself included, distance 0),
    sorted by increasing distance.

    Args:
        points: (B, N, 3) float coordinates (any unit).
        k: neighbours per point, 1 <= k <= N.
        method: "cdist" (torch.cdist + topk, any device), "kdtree" (scipy cKDTree per batch
            element, CPU) or "auto": kdtree on the CPU, cdist elsewhere. Both are exact; on a
            busy 2-core CPU topk over an N x N matrix is slow and erratic for N ~ 500, a KD-tree
            is ~1 ms.
    Returns:
        (B, N, k) int64 indices into the N points of the same batch element.
    """
    if points.ndim != 3:
        raise InputError(f"knn_graph: expected points (B, N, D), got shape {tuple(points.shape)}")
    n = points.shape[1]
    if not 1 <= k <= n:
        raise InputError(f"knn_graph: need 1 <= k <= N, got k={k} with N={n} points")
    if method == "auto":
        method = "kdtree" if points.device.type == "cpu" else "cdist"
    with torch.no_grad():  # indices carry no gradient
        if method == "cdist":
            return torch.cdist(points, points).topk(k, dim=-1, largest=False, sorted=True).indices
        if method == "kdtree":
            from scipy.spatial import cKDTree

            pts = points.detach().to(torch.float64).cpu().numpy()
            out = np.stack([cKDTree(p).query(p, k=k)[1].reshape(n, k) for p in pts])
            return torch.from_numpy(out.astype(np.int64)).to(points.device)
    raise InputError(f"knn_graph: method must be 'auto', 'cdist' or 'kdtree', got {method!r}")


def gather_neighbours(feats: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Neighbour features: (B, N, C) gathered by (B, N, k) indices -> (B, N, k, C)."""
    B, N, C = feats.shape
    k = idx.shape[-1]
    # index_select on the flattened batch is ~20x faster on the CPU than gather with an expanded index.
    offset = (torch.arange(B, device=idx.device) * N).view(B, 1, 1)
    flat = (idx + offset).reshape(-1)
    return feats.reshape(B * N, C).index_select(0, flat).view(B, N, k, C)


class EdgeConv(nn.Module):
    """One EdgeConv layer: ``p'_i = max_j act(Theta (p_j - p_i) + Phi p_i)``.

    With a single linear map followed by a monotone activation the max over neighbours can be
    taken before the activation, and ``Theta p_j`` is computed once per point rather than per
    edge: ``max_j act(A_i + B_j) = act(A_i + max_j B_j)`` with ``A = (Phi - Theta) p``,
    ``B = Theta p``. This is exact (no per-edge normalisation) and makes the layer O(N k C).
    """

    def __init__(self, in_channels: int, out_channels: int, negative_slope: float = 0.2):
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.theta = nn.Linear(in_channels, out_channels, bias=False)  # acts on p_j - p_i
        self.phi = nn.Linear(in_channels, out_channels, bias=True)  # acts on p_i
        self.act = nn.LeakyReLU(negative_slope)

    def forward(self, feats: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """feats (B, N, C_in), idx (B, N, k) -> (B, N, C_out)."""
        if feats.shape[-1] != self.in_channels:
            raise InputError(f"EdgeConv: expected {self.in_channels} input channels, got {feats.shape[-1]}")
        b = self.theta(feats)  # (B, N, C_out)
        a = self.phi(feats) - b
        b_max = gather_neighbours(b, idx).amax(dim=2)
        return self.act(a + b_max)


class EdgeConvGeometry(nn.Module):
    """C/G-AF's geometric feature branch: stacked EdgeConv layers on one k-NN graph.

    Args:
        in_channels: per-point input channels (3 = xyz).
        widths: output width of each EdgeConv layer; the paper's MLP {3, 64, 64, 64} is (64, 64, 64).
        k: neighbours in the graph (paper: 10).
    Forward:
        points (B, N, 3) metres (centred) -> (features (B, N, widths[-1]), idx (B, N, k)); the
        graph is returned so the attention fusion can reuse it.
    """

    def __init__(self, in_channels: int = 3, widths: Sequence[int] = (64, 64, 64), k: int = 10):
        super().__init__()
        if not widths:
            raise InputError("EdgeConvGeometry: widths must name at least one layer")
        self.k = int(k)
        chans = [in_channels, *widths]
        self.layers = nn.ModuleList(EdgeConv(chans[i], chans[i + 1]) for i in range(len(widths)))
        self.out_channels = int(widths[-1])

    def forward(self, points: torch.Tensor, idx: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        if idx is None:
            idx = knn_graph(points, min(self.k, points.shape[1]))
        x = points
        for layer in self.layers:
            x = layer(x, idx)
        return x, idx

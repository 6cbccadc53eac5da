"""Graph-attention layer (GAT) over a k-NN graph: C/G-AF III-C, eqs. (1)-(2).

Per head k: nodes are transformed by ``H^k``, attention coefficients over the neighbours j of
node i are ``ga_ij = softmax_j(LeakyReLU(ga^T [H x_i || H x_j]))`` (eq. 1), and the output is
``Theta(sum_j ga_ij H x_j)``; the K heads' outputs are concatenated (eq. 2; paper: K = 2).

Batched: nodes (B, N, F), neighbour indices (B, N, k) from the same k-NN graph as EdgeConv.
"""
from __future__ import annotations

import torch
from torch import nn

from ..errors import InputError
from .edgeconv import gather_neighbours


class GraphAttentionLayer(nn.Module):
    """Multi-head graph attention restricted to each node's k neighbours.

    Args:
        in_channels: node feature width F.
        out_channels: per-head output width F'.
        heads: number of attention mechanisms K (paper: 2).
        negative_slope: LeakyReLU slope inside the attention (GAT: 0.2).
    Forward:
        x (B, N, F), idx (B, N, k) -> (B, N, heads * F'); with ``return_attention=True`` also the
        attention weights (B, heads, N, k), which sum to 1 over the k neighbours.
    """

    def __init__(self, in_channels: int, out_channels: int, heads: int = 2, negative_slope: float = 0.2):
        super().__init__()
        if heads < 1:
            raise InputError(f"GraphAttentionLayer: heads must be >= 1, got {heads}")
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.heads = heads
        # All heads' H^k in one matmul: (F) -> (heads * F').
        self.H = nn.Linear(in_channels, heads * out_channels, bias=False)
        # ga^k = [a_src^k || a_dst^k] in R^{2F'}: the score splits into a per-node term for i and for j.
        self.att_i = nn.Parameter(torch.empty(heads, out_channels))
        self.att_j = nn.Parameter(torch.empty(heads, out_channels))
        self.bias = nn.Parameter(torch.zeros(heads * out_channels))
        self.leaky = nn.LeakyReLU(negative_slope)
        self.theta = nn.ELU()  # the output nonlinearity Theta of eq. (2)
        nn.init.xavier_uniform_(self.H.weight)
        nn.init.xavier_uniform_(self.att_i)
        nn.init.xavier_uniform_(self.att_j)

    @property
    def out_width(self) -> int:
        return self.heads * self.out_channels

    def forward(self, x: torch.Tensor, idx: torch.Tensor, return_attention: bool = False):
        if x.ndim != 3 or x.shape[-1] != self.in_channels:
            raise InputError(
                f"GraphAttentionLayer: expected nodes (B, N, {self.in_channels}), got {tuple(x.shape)}"
            )
        B, N, _ = x.shape
        h, c = self.heads, self.out_channels
        z = self.H(x)  # (B, N, h*c)
        zh = z.view(B, N, h, c)
        s_i = (zh * self.att_i).sum(-1)  # (B, N, h)
        s_j = (zh * self.att_j).sum(-1)  # (B, N, h)
        # Gather neighbour scores and transformed features once for all heads.
        s_nb = gather_neighbours(s_j, idx)  # (B, N, k, h)
        e = self.leaky(s_i.unsqueeze(2) + s_nb)  # (B, N, k, h)
        alpha = torch.softmax(e, dim=2)  # normalised over the k neighbours
        z_nb = gather_neighbours(z, idx).view(B, N, -1, h, c)  # (B, N, k, h, c)
        out = (alpha.unsqueeze(-1) * z_nb).sum(2).reshape(B, N, h * c)  # concat of heads
        out = self.theta(out + self.bias)
        if return_attention:
            return out, alpha.permute(0, 3, 1, 2)  # (B, heads, N, k)
        return out

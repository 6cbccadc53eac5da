"""ADD / ADD-S between batched poses in torch: the pose terms of the learned stages' losses,
used by the networks (DMG6D's logged fit error) and by training alike.

- ADD:   1/M sum_j || (R x_j + t) - (R_p x_j + t_p) ||
- ADD-S: 1/M sum_j min_k || (R x_j + t) - (R_p x_k + t_p) || (nearest neighbour: the index
  under no_grad, the distance differentiable)
"""
from __future__ import annotations

import torch


def transform(R: torch.Tensor, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Points x (B, M, 3) by poses R (B, [N,] 3, 3), t (B, [N,] 3) -> (B, [N,] M, 3).

    >>> R = torch.tensor([[[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]])       # 90 deg about z
    >>> transform(R, torch.tensor([[0.0, 0, 1]]), torch.tensor([[[1.0, 0, 0]]])).tolist()
    [[[0.0, 1.0, 1.0]]]
    """
    if R.ndim == 4:
        return torch.einsum("bnij,bmj->bnmi", R, x) + t.unsqueeze(2)
    return torch.einsum("bij,bmj->bmi", R, x) + t.unsqueeze(1)


def add_distances(pred_pts: torch.Tensor, target_pts: torch.Tensor, symmetric: torch.Tensor) -> torch.Tensor:
    """Mean point distance of predictions to the target, ADD or ADD-S per row.

    pred_pts (B, N, M, 3) (or (B, M, 3)), target_pts (B, M, 3), symmetric (B,) bool ->
    (B, N) (or (B,)) metres. ADD-S rows use the nearest target point of each predicted point.
    """
    single = pred_pts.ndim == 3
    if single:
        pred_pts = pred_pts.unsqueeze(1)
    B, N, M, _ = pred_pts.shape
    tgt = target_pts.unsqueeze(1).expand(B, N, M, 3)
    if bool(symmetric.any()):
        sym = symmetric.nonzero().flatten()
        with torch.no_grad():
            p = pred_pts[sym].reshape(len(sym), N * M, 3)
            nn_idx = torch.cdist(p, target_pts[sym]).argmin(-1).reshape(len(sym), N, M)
        matched = target_pts[sym].gather(1, nn_idx.reshape(len(sym), N * M, 1).expand(-1, -1, 3))
        tgt = tgt.clone()
        tgt[sym] = matched.reshape(len(sym), N, M, 3)
    d = (pred_pts - tgt).norm(dim=-1).mean(-1)
    return d[:, 0] if single else d

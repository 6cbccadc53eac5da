"""Pose losses of the learned stages, used by the networks themselves (a network's
``training_loss``) and by training: the pixel-wise fusion network's (section 3.2, eqs. 4-6;
C/G-AF eq. 3 is the same per-point ADD).

Per predicted point i with pose [R_i | t_i] and M model points x_j:

- eq. 4 (ADD):   L_i = 1/M sum_j || (R x_j + t) - (R_i x_j + t_i) ||
- eq. 5 (ADD-S, symmetric objects): L_i = 1/M sum_j min_k || (R x_j + t) - (R_i x_k + t_i) ||
  (nearest neighbour in torch: the index under no_grad, the distance differentiable)
- eq. 6 (with confidence c_i and weight w): L = 1/N sum_i (L_i c_i - w log c_i)

Parts whose symmetries are all discrete may instead be trained with the ADD to the closest
symmetric variant of the GT, L_i = min_s 1/M sum_j || (R S_s x_j + t + R s_s) - (R_i x_j + t_i) ||
(``min_sym`` rows): ADD-S also accepts poses that merely lay the model surface over itself
without being a symmetry (a box turned 90 degrees about its long side), and ICP then drifts
from those; the min-over-symmetries ADD has its minima only at true symmetries.

The refiner is trained with eq. 4/5 on its single (global) pose, without confidence.
"""
from __future__ import annotations

import torch

from ..errors import InputError
from ..geometry.rotations import quat_to_matrix_torch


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


def symmetric_gt_poses(R_gt: torch.Tensor, t_gt: torch.Tensor, sym_T: torch.Tensor
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """The GT pose's symmetric variants T_gt @ S: R_gt (B, 3, 3), t_gt (B, 3), sym_T (B, S, 4, 4)
    -> R (B, S, 3, 3), t (B, S, 3)."""
    Rs = R_gt.unsqueeze(1) @ sym_T[..., :3, :3]
    ts = t_gt.unsqueeze(1) + torch.einsum("bij,bsj->bsi", R_gt, sym_T[..., :3, 3])
    return Rs, ts


def min_symmetric_add(pred_pts: torch.Tensor, model_pts: torch.Tensor, R_gt: torch.Tensor, t_gt: torch.Tensor,
                      sym_T: torch.Tensor) -> torch.Tensor:
    """ADD to the closest symmetric variant of the GT pose (chosen per predicted pose).

    pred_pts (B, N, M, 3) predicted model points; model_pts (B, M, 3) object frame; R_gt
    (B, 3, 3), t_gt (B, 3); sym_T (B, S, 4, 4) symmetry transforms (identity included,
    padding with identities is harmless). Returns (B, N) metres.

    >>> x = torch.tensor([[[1.0, 0, 0], [-1.0, 0, 0]]])                # two points on the x axis
    >>> flip = torch.eye(4); flip[0, 0] = flip[1, 1] = -1.0             # 180 deg about z
    >>> S = torch.stack([torch.eye(4), flip])[None]
    >>> pred = transform(flip[None, :3, :3], torch.zeros(1, 3), x)[:, None]   # predicted: flipped
    >>> float(min_symmetric_add(pred, x, torch.eye(3)[None], torch.zeros(1, 3), S)[0, 0])
    0.0
    """
    Rs, ts = symmetric_gt_poses(R_gt, t_gt, sym_T)
    tgt = torch.einsum("bsij,bmj->bsmi", Rs, model_pts) + ts.unsqueeze(2)         # (B, S, M, 3)
    # The variant is picked on every ``sub``-th model point without gradient (B*N*S*M/sub
    # distances), then the ADD to it is taken on all M: the full (B, N, S, M) tensor would cost
    # S times an ADD per step.
    with torch.no_grad():
        sub = max(1, model_pts.shape[1] // 16)
        k = (pred_pts[:, :, None, ::sub] - tgt[:, None, :, ::sub]).norm(dim=-1).mean(-1).argmin(-1)   # (B, N)
    chosen = tgt[torch.arange(len(k), device=k.device)[:, None], k]                 # (B, N, M, 3)
    return (pred_pts - chosen).norm(dim=-1).mean(-1)


def pose_confidence_loss(out: dict[str, torch.Tensor], model_pts: torch.Tensor, R_gt: torch.Tensor,
                         t_gt: torch.Tensor, symmetric: torch.Tensor, w: float = 0.015,
                         points: torch.Tensor | None = None, sym_T: torch.Tensor | None = None,
                         min_sym: torch.Tensor | None = None
                         ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Eq. 6 over a batch (mean over samples).

    out: network outputs rot (B, N, 4), trans (B, N, 3) (centred frame), conf (B, N);
    model_pts (B, M, 3) object-frame points (m); R_gt (B, 3, 3), t_gt (B, 3) centred frame;
    symmetric (B,) bool. Returns (loss, {"dis": (B, N) per-point L_i, "dis_best": (B,) L of
    the most confident point}).

    Rows posed by correspondences (``out["coord_rows"]``, needs the observed centred
    ``points`` (B, N, 3)) share one Kabsch pose: their loss is that pose's ADD plus eq. 6
    with L_i = the distance of point i's predicted object coordinates to its GT ones.

    ``min_sym`` (B,) bool with ``sym_T`` (B, S, 4, 4): those rows use
    :func:`min_symmetric_add` instead of ADD-S (parts with only discrete symmetries).
    """
    R = out["R"] if "R" in out else quat_to_matrix_torch(out["rot"])
    pred = transform(R, out["trans"], model_pts)               # (B, N, M, 3)
    target = transform(R_gt, t_gt, model_pts)                  # (B, M, 3)
    dis = add_distances(pred, target, symmetric & ~min_sym if min_sym is not None else symmetric)   # (B, N)
    if min_sym is not None and bool(min_sym.any()):
        k = min_sym.nonzero().flatten()
        dis = dis.index_put((k,), min_symmetric_add(pred[k], model_pts[k], R_gt[k], t_gt[k], sym_T[k]))
    c = out["conf"].clamp(1e-6, 1.0)
    per_point, fit_add = dis, 0.0
    rows = out.get("coord_rows")
    if rows is not None and bool(rows.any()):
        if points is None:
            raise InputError("pose_confidence_loss: correspondence rows need the observed points (B, N, 3)")
        gt_coords = torch.einsum("bji,bnj->bni", R_gt, points - t_gt.unsqueeze(1))    # R_gt^T (p - t_gt)
        e = (out["coords"] - gt_coords).norm(dim=-1)                                  # (B, N)
        per_point = torch.where(rows[:, None], e, dis)
        fit_add = dis[rows, 0].sum() / len(dis)               # ADD of the Kabsch pose
    loss = (per_point * c - w * torch.log(c)).mean() + fit_add
    best = out["conf"].argmax(1)
    dis_best = dis.gather(1, best.unsqueeze(1)).squeeze(1)
    return loss, {"dis": dis.detach(), "dis_best": dis_best.detach()}


def refine_loss(R_delta: torch.Tensor, t_delta: torch.Tensor, model_pts: torch.Tensor, R_target: torch.Tensor,
                t_target: torch.Tensor, symmetric: torch.Tensor) -> torch.Tensor:
    """(B,) ADD/ADD-S of the refiner's residual pose against the target residual (both in the
    current estimate's object frame: target = T_cur^-1 T_gt)."""
    pred = transform(R_delta, t_delta, model_pts)
    target = transform(R_target, t_target, model_pts)
    return add_distances(pred, target, symmetric)

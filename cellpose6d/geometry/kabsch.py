"""Weighted least-squares rigid (Kabsch) and similarity (Umeyama) alignment.

DMG6D Eq. 7: given keypoints ``p_obj`` (object frame) and their predictions ``p_cam``
(camera frame), find ``R, t`` minimising ``sum_i w_i |p_cam_i - (s R p_obj_i + t)|^2``
(``s = 1`` unless ``scale=True``). Closed form: weighted centroids, SVD of the weighted
cross-covariance, reflection fix (Umeyama 1991, Eqs. 40-42).

Call it as ``kabsch(src=p_obj, dst=p_cam)`` to get ``T_cam_obj``.

>>> import numpy as np
>>> src = np.array([[0., 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
>>> R, t = kabsch(src, src + [0.1, 0.2, 0.3])
>>> np.allclose(R, np.eye(3)), np.round(t, 6).tolist()
(True, [0.1, 0.2, 0.3])
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError

if TYPE_CHECKING:  # pragma: no cover
    import torch


def _check(src, dst, weights) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim < 2 or src.shape[-1] != 3 or src.shape != dst.shape:
        raise InputError(f"kabsch: src and dst must both be (..., N, 3), got {src.shape} and {dst.shape}")
    if src.shape[-2] < 1:
        raise InputError("kabsch: need at least one correspondence (N >= 3 for a unique rotation)")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise InputError("kabsch: points contain NaN/inf")
    if weights is None:
        w = np.ones(src.shape[:-1])
    else:
        w = np.broadcast_to(np.asarray(weights, dtype=np.float64), src.shape[:-1])
        if not np.all(np.isfinite(w)) or np.any(w < 0):
            raise InputError("kabsch: weights must be finite and >= 0")
    wsum = w.sum(-1)
    if np.any(wsum <= 0):
        raise InputError("kabsch: all weights are zero in at least one problem; expected some weight > 0")
    return src, dst, w / wsum[..., None]


def umeyama(src, dst, weights=None, scale: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted similarity alignment ``dst ~ s R src + t``.

    Args:
        src, dst: (..., N, 3) corresponding points (any unit; t comes out in it).
        weights: (..., N) non-negative weights, or None for uniform; zero-weight points
            are ignored (e.g. outliers). Need >= 3 non-collinear weighted points for a
            unique R; degenerate sets still return *a* proper rotation.
        scale: estimate ``s``; False fixes s = 1 (Kabsch).

    Returns:
        R (..., 3, 3) proper rotations (det +1), t (..., 3), s (...) scale.
    """
    src, dst, w = _check(src, dst, weights)
    mu_s = np.einsum("...n,...nk->...k", w, src)
    mu_d = np.einsum("...n,...nk->...k", w, dst)
    xs = src - mu_s[..., None, :]
    xd = dst - mu_d[..., None, :]
    C = np.einsum("...n,...ni,...nj->...ij", w, xd, xs)  # weighted cross-covariance (dst x src)
    U, D, Vt = np.linalg.svd(C)
    d = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    d = np.where(d == 0, 1.0, d)
    S = np.ones(C.shape[:-2] + (3,))
    S[..., 2] = d
    R = (U * S[..., None, :]) @ Vt
    if scale:
        var_s = np.einsum("...n,...nk->...", w, xs * xs)
        s = np.sum(D * S, -1) / np.maximum(var_s, 1e-300)
    else:
        s = np.ones(C.shape[:-2])
    t = mu_d - s[..., None] * np.einsum("...ij,...j->...i", R, mu_s)
    return R, t, s


def kabsch(src, dst, weights=None) -> tuple[np.ndarray, np.ndarray]:
    """Weighted rigid alignment ``dst ~ R src + t`` (DMG6D Eq. 7).

    src, dst: (..., N, 3); weights: (..., N) >= 0 or None. Returns R (..., 3, 3), t (..., 3).
    """
    R, t, _ = umeyama(src, dst, weights, scale=False)
    return R, t


def kabsch_pose(src, dst, weights=None) -> np.ndarray:
    """Same as :func:`kabsch` but returns the (..., 4, 4) pose ``T_dst_src``."""
    R, t = kabsch(src, dst, weights)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def kabsch_torch(src: "torch.Tensor", dst: "torch.Tensor", weights: "torch.Tensor | None" = None,
                 scale: bool = False, eps: float = 1e-9):
    """Differentiable weighted Kabsch/Umeyama on torch tensors.

    Args:
        src, dst: (..., N, 3) float tensors; weights: (..., N) >= 0 or None.
        scale: also estimate the scale.

    Returns:
        ``(R, t)`` with R (..., 3, 3), t (..., 3); ``(R, t, s)`` when ``scale=True``.

    Gradients flow through ``torch.linalg.svd``; they are ill-conditioned when two singular
    values of the cross-covariance coincide (planar/degenerate point sets). The reflection
    fix uses a sign, whose gradient is zero. Computed in the input dtype (use float64 for
    exactness tests).
    """
    import torch

    if src.shape != dst.shape or src.shape[-1] != 3 or src.dim() < 2:
        raise InputError(f"kabsch_torch: src and dst must both be (..., N, 3), got {tuple(src.shape)} and {tuple(dst.shape)}")
    if weights is None:
        weights = torch.ones(src.shape[:-1], dtype=src.dtype, device=src.device)
    w = weights.to(src.dtype).expand(src.shape[:-1])
    w = w / w.sum(-1, keepdim=True).clamp_min(eps)
    mu_s = (w[..., None] * src).sum(-2)
    mu_d = (w[..., None] * dst).sum(-2)
    xs = src - mu_s[..., None, :]
    xd = dst - mu_d[..., None, :]
    C = (xd * w[..., None]).transpose(-1, -2) @ xs
    U, D, Vh = torch.linalg.svd(C)
    d = torch.sign(torch.linalg.det(U @ Vh)).detach()
    d = torch.where(d == 0, torch.ones_like(d), d)
    S = torch.ones(C.shape[:-2] + (3,), dtype=C.dtype, device=C.device)
    S = torch.cat([S[..., :2], d[..., None]], -1)
    R = (U * S[..., None, :]) @ Vh
    if scale:
        var_s = (w * (xs * xs).sum(-1)).sum(-1)
        s = (D * S).sum(-1) / var_s.clamp_min(eps)
    else:
        s = torch.ones(C.shape[:-2], dtype=C.dtype, device=C.device)
    t = mu_d - s[..., None] * (R @ mu_s[..., None])[..., 0]
    return (R, t, s) if scale else (R, t)

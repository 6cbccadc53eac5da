"""Rotation conversions, geodesic distance and random rotations / pose perturbations.

Conventions:
  * Quaternions are ``(w, x, y, z)`` (scalar first), any norm on input (normalised
    here); outputs are unit with ``w >= 0`` (the two-fold cover canonicalised).
  * Axis-angle is a rotation vector ``axis * angle`` (rad), angle in [0, pi].
  * The 6D representation (Zhou et al., CVPR 2019) is the first two *columns* of R,
    concatenated: ``[R[:, 0], R[:, 1]]``; Gram-Schmidt maps any non-degenerate 6-vector
    back to a rotation. (PyTorch3D's ``matrix_to_rotation_6d`` uses the first two rows
    instead: not interchangeable.)
  * All functions accept leading batch dimensions ``(..., )``.

Torch variants (``*_torch``) are differentiable and import torch lazily, so importing
this module stays cheap.

>>> import numpy as np
>>> R = axis_angle_to_matrix([0.0, 0.0, np.pi / 2])
>>> np.round(R @ [1.0, 0.0, 0.0], 6) + 0.0
array([0., 1., 0.])
>>> np.round(matrix_to_quat(R), 6)
array([0.707107, 0.      , 0.      , 0.707107])
>>> float(np.degrees(geodesic_angle(R, np.eye(3))))  # doctest: +ELLIPSIS
90.0...
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError

if TYPE_CHECKING:  # pragma: no cover
    import torch

_EPS = 1e-12


def _last_dim(x, n: int, what: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim < 1 or a.shape[-1] != n:
        raise InputError(f"{what}: expected shape (..., {n}), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{what}: contains NaN/inf")
    return a


def _mat(x, what: str = "R") -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim < 2 or a.shape[-2:] != (3, 3):
        raise InputError(f"{what}: expected shape (..., 3, 3), got {a.shape}")
    return a


def skew(v) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrix ``[v]_x`` with ``[v]_x w = v x w``."""
    v = np.asarray(v, dtype=np.float64)
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


# ----------------------------------------------------------------------------- quaternions

def quat_to_matrix(q) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z), normalised here -> (..., 3, 3) rotation matrices."""
    q = _last_dim(q, 4, "quaternion")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < _EPS):
        raise InputError("quaternion: zero-norm quaternion has no rotation; expected a non-zero (w, x, y, z)")
    w, x, y, z = np.moveaxis(q / n, -1, 0)
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_quat(R) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 4) unit quaternions (w, x, y, z) with w >= 0.

    Shepperd's method: picks the largest of (w, x, y, z) to divide by, so it is stable
    for every rotation, including 180-degree ones.
    """
    R = _mat(R)
    m = R.reshape(-1, 3, 3)
    tr = np.trace(m, axis1=1, axis2=2)
    # 4 * {w^2, x^2, y^2, z^2} from the diagonal.
    cand = np.stack([1 + tr, 1 + 2 * m[:, 0, 0] - tr, 1 + 2 * m[:, 1, 1] - tr, 1 + 2 * m[:, 2, 2] - tr], 1)
    k = np.argmax(cand, axis=1)
    q = np.empty((len(m), 4))
    for i in range(4):
        sel = k == i
        if not sel.any():
            continue
        a = m[sel]
        s = 2.0 * np.sqrt(np.maximum(cand[sel, i], _EPS))  # = 4 * |component i|
        if i == 0:
            q[sel] = np.stack([s / 4, (a[:, 2, 1] - a[:, 1, 2]) / s, (a[:, 0, 2] - a[:, 2, 0]) / s,
                               (a[:, 1, 0] - a[:, 0, 1]) / s], 1)
        elif i == 1:
            q[sel] = np.stack([(a[:, 2, 1] - a[:, 1, 2]) / s, s / 4, (a[:, 0, 1] + a[:, 1, 0]) / s,
                               (a[:, 0, 2] + a[:, 2, 0]) / s], 1)
        elif i == 2:
            q[sel] = np.stack([(a[:, 0, 2] - a[:, 2, 0]) / s, (a[:, 0, 1] + a[:, 1, 0]) / s, s / 4,
                               (a[:, 1, 2] + a[:, 2, 1]) / s], 1)
        else:
            q[sel] = np.stack([(a[:, 1, 0] - a[:, 0, 1]) / s, (a[:, 0, 2] + a[:, 2, 0]) / s,
                               (a[:, 1, 2] + a[:, 2, 1]) / s, s / 4], 1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    return q.reshape(R.shape[:-2] + (4,))


def quat_multiply(q1, q2) -> np.ndarray:
    """Hamilton product of (..., 4) wxyz quaternions: rotation ``q1`` after ``q2``."""
    q1 = _last_dim(q1, 4, "q1")
    q2 = _last_dim(q2, 4, "q2")
    w1, x1, y1, z1 = np.moveaxis(q1, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(q2, -1, 0)
    return np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                     w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], -1)


# ----------------------------------------------------------------------------- axis-angle

def axis_angle_to_matrix(rotvec) -> np.ndarray:
    """(..., 3) rotation vectors (axis * angle, rad) -> (..., 3, 3) via Rodrigues' formula."""
    v = _last_dim(rotvec, 3, "rotvec")
    th = np.linalg.norm(v, axis=-1)[..., None, None]
    K = skew(v)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(ths) / ths)          # sin(t)/t
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ths)) / ths**2)  # (1-cos t)/t^2
    return np.eye(3) + a * K + b * (K @ K)


def matrix_to_axis_angle(R) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 3) rotation vectors, angle in [0, pi] (via quaternions)."""
    q = matrix_to_quat(R)
    xyz = q[..., 1:]
    s = np.linalg.norm(xyz, axis=-1, keepdims=True)
    ang = 2.0 * np.arctan2(s, q[..., :1])
    scale = np.where(s < 1e-12, 2.0, ang / np.where(s < 1e-12, 1.0, s))  # small-angle limit 2
    return xyz * scale


def rotation_about_axis(axis, angle) -> np.ndarray:
    """(3, 3) rotation by ``angle`` (rad, scalar or (...,)) about a (3,) ``axis`` (normalised here)."""
    ax = _last_dim(axis, 3, "axis")
    n = np.linalg.norm(ax)
    if n < _EPS:
        raise InputError("axis: zero vector; expected a non-zero rotation axis")
    ang = np.asarray(angle, dtype=np.float64)
    return axis_angle_to_matrix((ax / n) * ang[..., None])


# ----------------------------------------------------------------------------- 6D (Zhou et al.)

def rot6d_to_matrix(x) -> np.ndarray:
    """(..., 6) -> (..., 3, 3): Gram-Schmidt on the two 3-vectors, which become R's columns 0 and 1."""
    x = _last_dim(x, 6, "rot6d")
    a1, a2 = x[..., :3], x[..., 3:]
    n1 = np.linalg.norm(a1, axis=-1, keepdims=True)
    b1 = a1 / np.maximum(n1, _EPS)
    u2 = a2 - np.sum(b1 * a2, -1, keepdims=True) * b1
    n2 = np.linalg.norm(u2, axis=-1, keepdims=True)
    if np.any(n1 < 1e-9) or np.any(n2 < 1e-9):
        raise InputError("rot6d: the two 3-vectors are zero or parallel; expected two independent columns")
    b2 = u2 / n2
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


def matrix_to_rot6d(R) -> np.ndarray:
    """(..., 3, 3) -> (..., 6): ``[R[:, 0], R[:, 1]]``."""
    R = _mat(R)
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


# ----------------------------------------------------------------------------- distances

def geodesic_angle(R1, R2) -> np.ndarray:
    """Angle (rad, in [0, pi]) of the relative rotation ``R1^T R2``; shapes broadcast over (...).

    Uses ``atan2(|sin|, cos)`` from the skew and trace parts, accurate near 0 and pi
    (``arccos`` of the trace loses ~1e-8 rad near 0).
    """
    R1, R2 = _mat(R1, "R1"), _mat(R2, "R2")
    D = np.swapaxes(R1, -1, -2) @ R2
    c = (np.trace(D, axis1=-2, axis2=-1) - 1.0) / 2.0
    w = np.stack([D[..., 2, 1] - D[..., 1, 2], D[..., 0, 2] - D[..., 2, 0], D[..., 1, 0] - D[..., 0, 1]], -1)
    s = np.linalg.norm(w, axis=-1) / 2.0
    return np.arctan2(s, c)


def project_to_so3(M) -> np.ndarray:
    """Nearest rotation (Frobenius) to (..., 3, 3) matrices, via SVD with det fix."""
    M = _mat(M, "M")
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    Dg = np.ones(M.shape[:-2] + (3,))
    Dg[..., 2] = d
    return (U * Dg[..., None, :]) @ Vt


# ----------------------------------------------------------------------------- random

def _rng(seed) -> np.random.Generator:
    return seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)


def random_rotations(n: int, seed: int | np.random.Generator | None = 0) -> np.ndarray:
    """(n, 3, 3) rotations uniform on SO(3) (normalised Gaussian quaternions)."""
    q = _rng(seed).standard_normal((int(n), 4))
    return quat_to_matrix(q)


def random_unit_vectors(n: int, seed: int | np.random.Generator | None = 0) -> np.ndarray:
    """(n, 3) directions uniform on the unit sphere."""
    v = _rng(seed).standard_normal((int(n), 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def perturb_rotation(R, angle_rad, seed: int | np.random.Generator | None = 0, frame: str = "outer") -> np.ndarray:
    """Rotate (..., 3, 3) ``R`` by exactly ``angle_rad`` (radians, scalar or (...,)) about
    uniformly random axes; ``geodesic_angle(R, result) == angle_rad`` for angles in [0, pi].

    frame: "outer" returns ``R_delta @ R`` (the axis lies in the outer frame, e.g. the camera
    frame for ``R_cam_obj``); "object" returns ``R @ R_delta`` (the axis lies in the rotated,
    object frame). Per matrix, one axis draw (3 standard normals) from ``seed``.
    """
    if frame not in ("outer", "object"):
        raise InputError(f"frame: expected 'outer' or 'object', got {frame!r}")
    from scipy.spatial.transform import Rotation

    R = _mat(R)
    batch = R.shape[:-2]
    n = int(np.prod(batch)) if batch else 1
    axes = random_unit_vectors(n, seed)
    ang = np.broadcast_to(np.asarray(angle_rad, dtype=np.float64), batch).reshape(n)
    # scipy's quaternion route (not Rodrigues): the profiler's perturbed-GT poses are defined by it.
    Rd = Rotation.from_rotvec(axes * ang[:, None]).as_matrix()
    Rn = R.reshape(n, 3, 3)
    return (Rd @ Rn if frame == "outer" else Rn @ Rd).reshape(R.shape)


def perturb_pose(T, rot_rad: float, trans_m: float, seed: int | np.random.Generator | None = 0,
                 frame: str = "outer") -> np.ndarray:
    """Perturb a 4x4 (or (..., 4, 4)) pose ``T_a_obj`` by exactly ``rot_rad`` (radians, about
    a random axis through the object origin) and exactly ``trans_m`` (metres, a random
    direction in frame a): ``geodesic_angle(R, R') == rot_rad`` and ``|t' - t| == trans_m``.

    frame: where the rotation axis lies, "outer" (frame a, ``R' = R_delta @ R``) or "object"
    (``R' = R @ R_delta``); see ``perturb_rotation``. Draws from ``seed``: all rotation axes,
    then all translation directions (for one pose: 3 normals, then 3 normals).
    """
    T = np.asarray(T, dtype=np.float64)
    if T.ndim < 2 or T.shape[-2:] != (4, 4):
        raise InputError(f"T: expected shape (..., 4, 4), got {T.shape}")
    rng = _rng(seed)
    out = T.copy()
    out[..., :3, :3] = perturb_rotation(T[..., :3, :3], rot_rad, rng, frame)
    batch = T.shape[:-2]
    n = int(np.prod(batch)) if batch else 1
    dirs = random_unit_vectors(n, rng).reshape(batch + (3,))
    out[..., :3, 3] = T[..., :3, 3] + trans_m * dirs
    return out


# ----------------------------------------------------------------------------- torch

def quat_to_matrix_torch(q: "torch.Tensor") -> "torch.Tensor":
    """(..., 4) wxyz quaternions (normalised here, differentiably) -> (..., 3, 3)."""
    import torch

    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    R = torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1)
    return R.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat_torch(R: "torch.Tensor") -> "torch.Tensor":
    """(..., 3, 3) -> (..., 4) unit wxyz quaternions with w >= 0 (Shepperd branch selection)."""
    import torch

    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cand = torch.stack([1 + tr, 1 + 2 * m00 - tr, 1 + 2 * m11 - tr, 1 + 2 * m22 - tr], -1)
    s = 2.0 * cand.clamp_min(1e-12).sqrt()  # 4 |q_i| for each candidate branch
    s0, s1, s2, s3 = s.unbind(-1)
    q0 = torch.stack([s0 / 4, (m21 - m12) / s0, (m02 - m20) / s0, (m10 - m01) / s0], -1)
    q1 = torch.stack([(m21 - m12) / s1, s1 / 4, (m01 + m10) / s1, (m02 + m20) / s1], -1)
    q2 = torch.stack([(m02 - m20) / s2, (m01 + m10) / s2, s2 / 4, (m12 + m21) / s2], -1)
    q3 = torch.stack([(m10 - m01) / s3, (m02 + m20) / s3, (m12 + m21) / s3, s3 / 4], -1)
    allq = torch.stack([q0, q1, q2, q3], -2)  # (..., 4 branches, 4)
    k = cand.argmax(-1)
    q = torch.gather(allq, -2, k[..., None, None].expand(k.shape + (1, 4))).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def rot6d_to_matrix_torch(x: "torch.Tensor") -> "torch.Tensor":
    """(..., 6) -> (..., 3, 3), differentiable Gram-Schmidt; columns as in :func:`rot6d_to_matrix`."""
    import torch

    a1, a2 = x[..., :3], x[..., 3:]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    u2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = u2 / u2.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def matrix_to_rot6d_torch(R: "torch.Tensor") -> "torch.Tensor":
    """(..., 3, 3) -> (..., 6): ``[R[:, 0], R[:, 1]]``."""
    import torch

    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def geodesic_angle_torch(R1: "torch.Tensor", R2: "torch.Tensor") -> "torch.Tensor":
    """Angle (rad) of ``R1^T R2``, (...,). Differentiable; the atan2 form has finite
    gradients at angle 0 except exactly at it (add a tiny noise or use a chordal loss there)."""
    import torch

    D = R1.transpose(-1, -2) @ R2
    c = (D.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0
    w = torch.stack([D[..., 2, 1] - D[..., 1, 2], D[..., 0, 2] - D[..., 2, 0], D[..., 1, 0] - D[..., 0, 1]], -1)
    s = w.norm(dim=-1) / 2.0
    return torch.atan2(s, c)

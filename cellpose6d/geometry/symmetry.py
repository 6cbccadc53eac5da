"""Object symmetries as sets of object-frame transforms, and symmetry-aware pose distance.

A symmetry transform ``S`` (4x4, object frame) maps the model onto itself, so the poses
``T_cam_obj`` and ``T_cam_obj @ S`` look identical. BOP convention: continuous
symmetries (rotation about ``axis`` through ``offset``) are discretised and composed as
``S = S_cont @ S_disc`` (bop_toolkit ``get_symmetry_transformations``); unlike that
function the identity is always included and comes first.

>>> import numpy as np, trimesh
>>> from cellpose6d.objects.model import ObjectModel, ContinuousSymmetry
>>> cyl = ObjectModel("cyl", 1, trimesh.creation.cylinder(0.02, 0.05), 0.064,
...                   symmetries_continuous=[ContinuousSymmetry(np.array([0., 0, 1]))])
>>> symmetry_transforms(cyl, n_continuous=8).shape
(8, 4, 4)
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from .rotations import geodesic_angle, rotation_about_axis


def _continuous_transforms(axis, offset, n: int) -> np.ndarray:
    """(n, 4, 4) rotations by 2 pi k / n (k = 0..n-1) about ``axis`` through ``offset`` (m)."""
    axis = np.asarray(axis, dtype=np.float64).reshape(3)
    offset = np.asarray(offset, dtype=np.float64).reshape(3)
    Rs = rotation_about_axis(axis, 2.0 * np.pi * np.arange(n) / n)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rs
    T[:, :3, 3] = offset - Rs @ offset
    return T


def _discrete_with_identity(model) -> np.ndarray:
    disc = np.asarray(getattr(model, "symmetries_discrete", np.zeros((0, 4, 4))), dtype=np.float64)
    if disc.size and disc.shape[1:] != (4, 4):
        raise InputError(f"symmetries_discrete must be (S, 4, 4), got {disc.shape}")
    disc = disc.reshape(-1, 4, 4)
    is_id = np.all(np.isclose(disc, np.eye(4), atol=1e-9), axis=(1, 2))  # one vectorised test, not one per T
    return np.concatenate([np.eye(4)[None], disc[~is_id]], 0)


def symmetry_transforms(model, n_continuous: int = 36) -> np.ndarray:
    """(S, 4, 4) object-frame symmetry transforms of ``model``, identity first.

    ``model``: anything with ``symmetries_discrete`` ((D, 4, 4), identity optional) and
    ``symmetries_continuous`` (list of objects with ``axis``, ``offset``), e.g. ObjectModel.
    Each continuous symmetry is sampled at ``n_continuous`` angles 2 pi k / n; with several
    continuous axes the product of their samples is used (BOP itself supports one axis;
    for a sphere-like part this grid is an approximation). S = n_cont^c * (D + 1).
    """
    if n_continuous < 1:
        raise InputError(f"n_continuous must be >= 1, got {n_continuous}")
    out = _discrete_with_identity(model)
    for cs in getattr(model, "symmetries_continuous", []) or []:
        C = _continuous_transforms(cs.axis, getattr(cs, "offset", np.zeros(3)), int(n_continuous))
        # S_cont @ S_disc, discrete-major: the first n_continuous entries are the pure continuous ones
        out = np.einsum("cij,djk->dcik", C, out).reshape(-1, 4, 4)
    return out


def _min_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation taking unit vector ``a`` to unit vector ``b`` (3, 3)."""
    c = float(np.clip(a @ b, -1.0, 1.0))
    v = np.cross(a, b)
    s = np.linalg.norm(v)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(perp) < 1e-6:
            perp = np.cross(a, [0.0, 1.0, 0.0])
        return rotation_about_axis(perp, np.pi)
    return rotation_about_axis(v / s, np.arctan2(s, c))


def closest_symmetric_pose(T_est: np.ndarray, T_gt: np.ndarray, model, n_continuous: int = 36,
                           syms: np.ndarray | None = None) -> np.ndarray:
    """The pose ``T_gt @ S`` (S a symmetry of ``model``) closest in rotation to ``T_est``.

    Ties in rotation (within 1e-9 rad) go to the smaller translation distance. With one
    continuous symmetry axis the optimum over the axis angle is found in closed form
    (the minimal angle is the angle between the axis mapped by both poses), so the result
    is exact, not limited to the ``n_continuous`` grid; with several continuous axes the
    grid of :func:`symmetry_transforms` is searched. ``syms``: that grid, when the caller
    already has it (``symmetry_transforms(model, n_continuous)``; saves rebuilding it per call).
    """
    T_est = np.asarray(T_est, dtype=np.float64)
    T_gt = np.asarray(T_gt, dtype=np.float64)
    if T_est.shape != (4, 4) or T_gt.shape != (4, 4):
        raise InputError(f"expected 4x4 poses, got {T_est.shape} and {T_gt.shape}")
    conts = list(getattr(model, "symmetries_continuous", []) or [])
    if len(conts) != 1:
        cands = T_gt @ (symmetry_transforms(model, n_continuous) if syms is None else np.asarray(syms, float))
    else:
        axis = np.asarray(conts[0].axis, dtype=np.float64).reshape(3)
        axis = axis / np.linalg.norm(axis)
        offset = np.asarray(getattr(conts[0], "offset", np.zeros(3)), dtype=np.float64).reshape(3)
        Rg, Re = T_gt[:3, :3], T_est[:3, :3]
        cands = []
        for Sd in _discrete_with_identity(model):
            # Want Rot(axis, th) ~ D with D = Rg^T Re Sd_R^T; D = M Rot(axis, psi) where M is the
            # smallest rotation taking axis to D axis; th = psi is optimal.
            D = Rg.T @ Re @ Sd[:3, :3].T
            M = _min_rotation(axis, D @ axis)
            Rc = M.T @ D  # fixes the axis: a rotation about it
            Sc = np.eye(4)
            Sc[:3, :3] = Rc
            Sc[:3, 3] = offset - Rc @ offset
            cands.append(T_gt @ Sc @ Sd)
        cands = np.asarray(cands)
    rot = geodesic_angle(T_est[:3, :3][None], cands[:, :3, :3])
    tr = np.linalg.norm(cands[:, :3, 3] - T_est[:3, 3], axis=1)
    best = np.lexsort((tr, np.round(rot / 1e-9)))[0]
    return cands[best]


def symmetric_pose_distance(T_a: np.ndarray, T_b: np.ndarray, model, n_continuous: int = 36,
                            syms: np.ndarray | None = None) -> tuple[float, float]:
    """(rotation error rad, translation error m) between ``T_a`` and the closest symmetric
    equivalent of ``T_b`` (see :func:`closest_symmetric_pose`; ``syms`` as there). Both poses
    ``T_cam_obj``."""
    Tb = closest_symmetric_pose(T_a, T_b, model, n_continuous, syms)
    rot = float(geodesic_angle(np.asarray(T_a)[:3, :3], Tb[:3, :3]))
    return rot, float(np.linalg.norm(np.asarray(T_a)[:3, 3] - Tb[:3, 3]))

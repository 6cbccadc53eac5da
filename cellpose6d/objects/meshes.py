"""A mesh (m) + metadata -> :class:`ObjectModel`: mesh validation (units, watertightness,
degenerate meshes), diameter, surface samples + normals, FPS keypoints, colour. The one place
every loader (library dirs, built-in parts, BOP ``models/`` folders, imported meshes) builds
its models with.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import trimesh

from ..errors import ModelError
from ..geometry.sampling import farthest_point_sampling
from .model import ContinuousSymmetry, GraspSet, ObjectModel

# Largest plausible part extent (m). A bin-picking part bigger than this is a mesh in mm.
MAX_EXTENT_M = 2.0
MIN_EXTENT_M = 1e-3


# ---------------------------------------------------------------- validation + derived data

def validate_mesh(mesh: Any, name: str, check_watertight: bool = True) -> trimesh.Trimesh:
    """Check that ``mesh`` is a usable triangle mesh in metres; returns it.

    Raises ModelError when it is not a Trimesh, is empty, has NaN/inf vertices, is implausibly
    large (> 2 m: probably millimetres passed as metres) or tiny (< 1 mm), or, with
    ``check_watertight``, is not closed.
    """
    if not isinstance(mesh, trimesh.Trimesh):
        raise ModelError(f"object {name!r}: expected a trimesh.Trimesh, got {type(mesh).__name__}")
    if len(mesh.vertices) == 0 or len(mesh.faces) == 0:
        raise ModelError(f"object {name!r}: mesh is empty ({len(mesh.vertices)} vertices, "
                         f"{len(mesh.faces)} faces); expected a triangle mesh")
    v = np.asarray(mesh.vertices)
    if not np.all(np.isfinite(v)):
        raise ModelError(f"object {name!r}: mesh has {int((~np.isfinite(v)).any(1).sum())} NaN/inf vertices; "
                         "expected finite coordinates in metres")
    ext = float(np.max(v.max(0) - v.min(0)))
    if ext > MAX_EXTENT_M:
        raise ModelError(f"object {name!r}: mesh extent {ext:.3g} m is implausible for a part; is it in "
                         f"millimetres? expected metres (import with units='mm' to convert)")
    if ext < MIN_EXTENT_M:
        raise ModelError(f"object {name!r}: mesh extent {ext * 1e3:.3g} mm is implausibly small; "
                         "expected metres (was a metre mesh imported with units='mm'?)")
    if check_watertight and not mesh.is_watertight:
        raise ModelError(f"object {name!r}: mesh is not watertight (open boundary or non-manifold edges); "
                         "expected a closed surface (pass check_watertight=False for scanned meshes)")
    return mesh


def mesh_diameter(mesh: trimesh.Trimesh) -> float:
    """Largest distance between two vertices (m), BOP ``diameter``; uses the convex hull's
    vertices (the extremes are hull vertices) and chunked pairwise distances."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    try:
        h = np.asarray(mesh.convex_hull.vertices, dtype=np.float64)
        if len(h) >= 2:
            v = h
    except Exception:  # degenerate (flat) meshes: qhull fails, fall back to all vertices
        pass
    best = 0.0
    step = max(1, 4_000_000 // max(len(v), 1))
    for i in range(0, len(v), step):
        d = np.linalg.norm(v[i:i + step, None, :] - v[None, :, :], axis=2)
        best = max(best, float(d.max()))
    return best


def sample_surface(mesh: trimesh.Trimesh, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` area-weighted surface samples (n, 3) m and their unit face normals (n, 3);
    deterministic given ``seed``."""
    pts, fi = trimesh.sample.sample_surface(mesh, int(n), seed=seed)
    nrm = np.asarray(mesh.face_normals[fi], dtype=np.float64)
    return np.asarray(pts, dtype=np.float64), nrm


def _as_sym_discrete(s: Any, name: str) -> np.ndarray:
    if s is None:
        return np.zeros((0, 4, 4))
    a = np.asarray(s, dtype=np.float64)
    if a.size == 0:
        return np.zeros((0, 4, 4))
    a = a.reshape(-1, 4, 4) if a.ndim != 3 else a
    if a.shape[1:] != (4, 4) or not np.all(np.isfinite(a)):
        raise ModelError(f"object {name!r}: symmetries_discrete must be (S, 4, 4) finite, got {a.shape}")
    for T in a:
        R = T[:3, :3]
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
            raise ModelError(f"object {name!r}: a discrete symmetry is not a proper rotation "
                             "(expected R orthonormal with det +1; reflections are not pose symmetries)")
    # The identity is implicit: drop it if given.
    keep = [T for T in a if np.abs(T - np.eye(4)).max() > 1e-9]
    return np.array(keep).reshape(-1, 4, 4)


def _as_sym_continuous(s: Any, name: str) -> list[ContinuousSymmetry]:
    out = []
    for c in s or []:
        if isinstance(c, dict):
            c = ContinuousSymmetry(np.asarray(c["axis"], float), np.asarray(c.get("offset", [0, 0, 0]), float))
        ax = np.asarray(c.axis, dtype=np.float64).reshape(3)
        nrm = np.linalg.norm(ax)
        if not np.isfinite(nrm) or nrm < 1e-9:
            raise ModelError(f"object {name!r}: continuous symmetry axis {ax} is not a non-zero 3-vector")
        out.append(ContinuousSymmetry(ax / nrm, np.asarray(c.offset, dtype=np.float64).reshape(3)))
    return out


def build_model(name: str, obj_id: int, mesh: trimesh.Trimesh, *, symmetries_discrete=None,
                symmetries_continuous=None, adds_symmetric: bool | None = None, color=None,
                n_points: int = 2000, n_keypoints: int = 8, grasps: GraspSet | None = None,
                check_watertight: bool = True, seed: int = 0, diameter: float | None = None,
                keypoints: np.ndarray | None = None) -> ObjectModel:
    """An ObjectModel from a mesh in metres (object frame).

    Computes the diameter (unless given, e.g. from BOP models_info), ``n_points`` surface
    samples + normals (deterministic given ``seed``) and ``n_keypoints`` FPS keypoints on those
    samples (unless ``keypoints`` (K, 3) m are given, e.g. the shipped ones). ``adds_symmetric``
    defaults to "has any symmetry". Raises ModelError on a bad mesh (see validate_mesh).
    """
    validate_mesh(mesh, name, check_watertight)
    sd = _as_sym_discrete(symmetries_discrete, name)
    sc = _as_sym_continuous(symmetries_continuous, name)
    if diameter is None:
        diameter = mesh_diameter(mesh)
    pts, nrm = sample_surface(mesh, n_points, seed=seed)
    if keypoints is None:
        keypoints = pts[farthest_point_sampling(pts, n_keypoints)] if n_keypoints > 0 else np.zeros((0, 3))
    keypoints = np.asarray(keypoints, dtype=np.float64).reshape(-1, 3)
    if color is None:
        color = _mesh_color(mesh)
    color = np.clip(np.asarray(color, dtype=float).reshape(3), 0, 255).astype(np.uint8)
    if adds_symmetric is None:
        adds_symmetric = len(sd) > 0 or len(sc) > 0
    return ObjectModel(name=name, obj_id=int(obj_id), mesh=mesh, diameter=float(diameter),
                       symmetries_discrete=sd, symmetries_continuous=sc, keypoints=keypoints,
                       grasps=grasps if grasps is not None else GraspSet.empty(), points=pts, normals=nrm,
                       color=color, adds_symmetric=bool(adds_symmetric))


def mesh_vertex_color(mesh: trimesh.Trimesh) -> np.ndarray | None:
    """(3,) mean vertex colour when the mesh carries real (non-constant) ones, else None."""
    try:
        if mesh.visual.kind == "vertex":
            c = np.asarray(mesh.visual.vertex_colors)[:, :3].astype(float)
            if len(c) and c.std() > 0:
                return c.mean(0)
    except Exception:  # trimesh visuals of odd files can fail to resolve; colour is cosmetic
        pass
    return None


def _mesh_color(mesh: trimesh.Trimesh) -> np.ndarray:
    """Mean vertex colour when the mesh carries real ones, else the default grey."""
    c = mesh_vertex_color(mesh)
    return np.array([160, 160, 170], dtype=float) if c is None else c

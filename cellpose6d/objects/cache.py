"""Per-model derived data (dense surface samples, KD-trees, Open3D clouds, FPFH features),
computed on first use and cached for the life of the ObjectModel.

Used by the point-based stages (FPFH estimator, ICP refiners); keyed by the model object,
so two libraries with the same names never share entries.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..errors import InputError
from .model import ObjectModel

# id(model) -> (model, cache dict). Holding the model keeps its id from being reused by
# another object while the entry lives; libraries are few and small.
_CACHE: dict[int, tuple[ObjectModel, dict]] = {}
_CACHE_MAX = 256

# Fit statistics are measured against this many mesh samples, so that an RMSE reflects the
# alignment rather than the spacing of the model's own (sparser) samples.
FIT_POINTS = 8000


def model_cache(model: ObjectModel) -> dict:
    """A per-model dict for derived data. Cleared when it grows past a few hundred models
    (a long-running process that loads many libraries)."""
    ent = _CACHE.get(id(model))
    if ent is None or ent[0] is not model:
        if len(_CACHE) >= _CACHE_MAX:
            _CACHE.clear()
        ent = (model, {})
        _CACHE[id(model)] = ent
    return ent[1]


def model_points(model: ObjectModel) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) surface samples and (N, 3) unit normals of the model (object frame, m).
    Falls back to the mesh vertices / vertex normals when the model carries no samples."""
    c = model_cache(model)
    if "pts" not in c:
        pts = np.asarray(model.points, dtype=np.float64).reshape(-1, 3)
        nrm = np.asarray(model.normals, dtype=np.float64).reshape(-1, 3)
        if len(pts) == 0:
            pts = np.asarray(model.mesh.vertices, dtype=np.float64)
            nrm = np.asarray(model.mesh.vertex_normals, dtype=np.float64)
        if len(nrm) != len(pts):
            raise InputError(f"object {model.name!r}: {len(pts)} points but {len(nrm)} normals; expected one each")
        c["pts"], c["nrm"] = pts, nrm
    return c["pts"], c["nrm"]


def dense_model_points(model: ObjectModel, n: int | None, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Surface samples (N, 3) m and unit normals (N, 3): the model's own samples when ``n``
    is None or not more than it has, else ~``n`` points sampled evenly on the mesh (seeded,
    cached) with their face normals. Point-to-point ICP slides on sparse samples (a few mm
    apart on a 20 cm part with 2000 samples), so it gets a denser target."""
    pts, nrm = model_points(model)
    if n is None or n <= len(pts):
        return pts, nrm
    c = model_cache(model)
    key = ("dense", int(n), int(seed))
    if key not in c:
        import trimesh

        p, fi = trimesh.sample.sample_surface_even(model.mesh, int(n), seed=seed)
        c[key] = (np.asarray(p, dtype=np.float64), np.asarray(model.mesh.face_normals[fi], dtype=np.float64))
    return c[key]


def model_tree(model: ObjectModel) -> cKDTree:
    """KD-tree of the model's dense surface samples (``FIT_POINTS``), cached."""
    c = model_cache(model)
    if "tree" not in c:
        c["tree"] = cKDTree(dense_model_points(model, FIT_POINTS)[0])
    return c["tree"]


def model_sample_tree(model: ObjectModel) -> cKDTree:
    """KD-tree of the model's own surface samples (:func:`model_points`), cached."""
    c = model_cache(model)
    if "sample_tree" not in c:
        c["sample_tree"] = cKDTree(model_points(model)[0])
    return c["sample_tree"]

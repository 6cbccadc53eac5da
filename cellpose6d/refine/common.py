"""Fit statistics and visibility shared by the point-based refiners (Open3D ICP, KISS-ICP).

All points in metres; poses 4x4 float64 ``T_cam_obj``.
"""
from __future__ import annotations

import numpy as np

from ..geometry.clouds import check_points, check_pose, voxel_subsample  # noqa: F401 (re-export)
from ..geometry.memo import memoised
from ..geometry.transforms import invert, transform_points
from ..objects.cache import dense_model_points, model_cache, model_points, model_sample_tree, model_tree  # noqa: F401
from ..objects.model import ObjectModel
from ..types import RefineFit


def fit_stats(observed_cam: np.ndarray, model: ObjectModel, T_cam_obj: np.ndarray,
              inlier_dist: float, dense: bool = True) -> tuple[float, float]:
    """(fitness, inlier_rmse): fraction of (N, 3) observed camera-frame points within
    ``inlier_dist`` (m) of the model's surface samples at ``T_cam_obj``, and the RMS
    distance (m) of those inliers (inf when none). One definition for every refiner, so
    fits are comparable. ``dense``: against ``FIT_POINTS`` dense mesh samples (the
    point-based refiners), else against the model's own samples (the learned refiner).

    >>> import trimesh
    >>> from cellpose6d.objects.meshes import build_model
    >>> m = build_model("cube", 1, trimesh.creation.box((0.04, 0.04, 0.04)), n_points=500)
    >>> on = np.array([[0.02, 0.0, 0.5], [0.0, 0.02, 0.5]])            # on two faces of the cube at z = 0.5 m
    >>> T = np.eye(4); T[2, 3] = 0.5
    >>> fit_stats(np.vstack([on, [[0.0, 0.0, 0.6]]]), m, T, 0.005)[0]   # the third point is 8 cm away
    0.6666666666666666
    """
    if len(observed_cam) == 0:
        return 0.0, float("inf")
    tree = model_tree(model) if dense else model_sample_tree(model)
    d, _ = tree.query(transform_points(invert(T_cam_obj), observed_cam), k=1, distance_upper_bound=inlier_dist)
    inl = np.isfinite(d)
    rmse = float(np.sqrt(np.mean(d[inl] ** 2))) if inl.any() else float("inf")
    return float(inl.mean()), rmse


def visible_model_mask(pts: np.ndarray, nrm: np.ndarray, T_cam_obj: np.ndarray) -> np.ndarray:
    """(N,) bool: which of the (N, 3) object-frame samples with normals ``nrm`` face the camera
    at ``T_cam_obj`` (back-face culling; no self-occlusion test). Used to match a partial
    view against the part's visible side only."""
    p_cam = transform_points(T_cam_obj, pts)
    n_cam = nrm @ T_cam_obj[:3, :3].T
    return np.einsum("ij,ij->i", n_cam, -p_cam) > 0.0


def prepare_observed(refiner, observed: np.ndarray, model: ObjectModel, T_init: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, RefineFit] | None]:
    """Shared start of the point-based refiners: validate, voxel-subsample the (N, 3) observed
    points with the refiner's ``voxel_m`` / ``max_points`` / ``seed``. Returns (points, T_init,
    early): ``early`` is the unrefined (T, fit) when fewer than ``min_points`` remain, else None."""
    obs = check_points(observed)
    T_init = check_pose(T_init)
    v, n, sd = refiner.voxel_m, refiner.max_points, refiner.seed
    # once per observed array, voxel, cap and seed within a call_memo (each hypothesis of an instance)
    obs = memoised(("voxel_subsample", id(obs), v, n, sd), (obs,), lambda: voxel_subsample(obs, v, n, sd))
    if len(obs) < refiner.min_points:
        f, r = fit_stats(obs, model, T_init, refiner.fit_inlier_m)
        return obs, T_init, (T_init.copy(), RefineFit(fitness=f, inlier_rmse=r, iterations=0))
    return obs, T_init, None

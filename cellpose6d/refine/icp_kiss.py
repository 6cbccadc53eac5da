"""KISS-ICP refiner: ``kiss_icp.registration.Registration.align_points_to_map`` (point-to-point
ICP with a Geman-McClure kernel, Gauss-Newton) against a ``kiss_icp.mapping.VoxelHashMap``,
with parameters at object scale (KISS-ICP's defaults are for LiDAR odometry: 0.5-1 m voxels).

Direction: by default the observed points are aligned to a voxel map of the model's surface
samples (scene -> model; the map is built once per model and cached), as with the Open3D
refiners. ``direction="model_to_scene"`` builds a map of the observed points per call and
aligns the model samples facing the camera at the initial pose to it.

KISS-ICP's correspondence search looks only in the 27 voxels around a point: the voxel size
bounds the reach, and the points held per voxel set the cost per point (measured: ~8 us per
observed point per iteration with 50 points per voxel of 0.1 d, ~1.5 us with a sparse map).
"""
from __future__ import annotations

import numpy as np
from kiss_icp.mapping import VoxelHashMap
from kiss_icp.registration import Registration

from ..errors import ConfigError
from ..geometry.transforms import invert
from ..objects.model import ObjectModel
from ..types import RefineFit
from .base import PointRefiner
from ..geometry.rotations import project_to_so3
from .common import dense_model_points, fit_stats, model_cache, prepare_observed, visible_model_mask

DIRECTIONS = ("scene_to_model", "model_to_scene")


class KissICPRefiner(PointRefiner):
    """Args (lengths relative to the object diameter ``d`` unless suffixed ``_m``):
        max_corr_rel: correspondence distance = max_corr_rel * d.
        kernel_rel: Geman-McClure kernel scale = kernel_rel * d (default max_corr_rel / 3, the
            ratio KISS-ICP's adaptive threshold uses).
        voxel_rel: map voxel size = voxel_rel * d. Correspondences are searched in the 3x3x3
            voxels around a point, so the reach is 1-2 voxels whatever ``max_corr_rel`` says;
            the cost per point grows with the points held in those 27 voxels.
        max_points_per_voxel: map points kept per voxel.
        max_iterations / convergence: Gauss-Newton iterations; stop when the update's norm
            (rad and m stacked) is below ``convergence``.
        voxel_m / max_points: observed-point subsampling (as the Open3D refiners).
        direction: "scene_to_model" (default) or "model_to_scene".
        visible_only / visibility_rounds: scene -> model against only the model samples facing
            the camera at the current estimate, re-selected this many times (as the Open3D
            refiners); model -> scene always aligns the facing samples. cull_first_stage=False
            aligns against all samples in the first round.
        threads: KISS-ICP worker threads (1: objects are small; 0 = all cores).
        model_points_n: map / source = this many points sampled on the mesh (None = the
            model's own samples); point-to-point needs a denser target than 2000 samples.
        fit_inlier_m: inlier distance (m) of the reported fitness / RMSE.
    """

    name = "kiss"

    def __init__(self, max_corr_rel: float = 0.1, kernel_rel: float | None = None,
                 voxel_rel: float = 0.1, max_points_per_voxel: int = 10,
                 max_iterations: int = 30, convergence: float = 1e-5,
                 voxel_m: float = 0.003, max_points: int | None = 500,
                 direction: str = "scene_to_model", visible_only: bool = True, visibility_rounds: int = 2,
                 cull_first_stage: bool = False,
                 threads: int = 1, model_points_n: int | None = 8000,
                 fit_inlier_m: float = 0.005, min_points: int = 20, seed: int = 0) -> None:
        if direction not in DIRECTIONS:
            raise ConfigError(f"kiss direction {direction!r}; expected one of {DIRECTIONS}")
        if max_corr_rel <= 0 or voxel_rel <= 0:
            raise ConfigError(f"max_corr_rel and voxel_rel must be > 0 (fractions of the diameter), "
                              f"got {max_corr_rel}, {voxel_rel}")
        if kernel_rel is not None and kernel_rel <= 0:
            raise ConfigError(f"kernel_rel must be > 0, got {kernel_rel}")
        if max_iterations < 1 or max_points_per_voxel < 1:
            raise ConfigError("max_iterations and max_points_per_voxel must be >= 1")
        self.max_corr_rel = float(max_corr_rel)
        self.kernel_rel = float(kernel_rel) if kernel_rel is not None else self.max_corr_rel / 3.0
        self.voxel_rel, self.max_points_per_voxel = float(voxel_rel), int(max_points_per_voxel)
        self.max_iterations, self.convergence = int(max_iterations), float(convergence)
        self.voxel_m, self.max_points = float(voxel_m), max_points
        self.direction, self.threads = direction, int(threads)
        self.visible_only, self.visibility_rounds = bool(visible_only), max(1, int(visibility_rounds))
        self.cull_first_stage = bool(cull_first_stage)
        self.model_points_n = None if model_points_n is None else int(model_points_n)
        self.fit_inlier_m, self.min_points, self.seed = float(fit_inlier_m), int(min_points), int(seed)
        # One Gauss-Newton step per call, so that the iterations can be counted (the library
        # does not report them); the map is built once, so a step costs the same as inside
        # the library's own loop.
        self._step = Registration(max_num_iterations=1, convergence_criterion=0.0,
                                  max_num_threads=self.threads)

    def _map(self, pts: np.ndarray, d: float) -> VoxelHashMap:
        voxel = self.voxel_rel * d
        # max_distance only matters for odometry (dropping far points); keep everything.
        vm = VoxelHashMap(voxel_size=voxel, max_distance=1e6, max_points_per_voxel=self.max_points_per_voxel)
        vm.add_points(np.ascontiguousarray(pts, dtype=np.float64))
        return vm

    def _model_map(self, model: ObjectModel) -> VoxelHashMap:
        c = model_cache(model)
        key = ("kiss_map", self.voxel_rel, self.max_corr_rel, self.max_points_per_voxel, self.model_points_n)
        if key not in c:
            c[key] = self._map(dense_model_points(model, self.model_points_n)[0], model.diameter)
        return c[key]

    def refine_points(self, observed: np.ndarray, model: ObjectModel, T_init: np.ndarray
                      ) -> tuple[np.ndarray, RefineFit]:
        """``observed`` (N, 3) camera-frame points (m), ``T_init`` 4x4 T_cam_obj -> (T_cam_obj, fit)."""
        obs, T_init, early = prepare_observed(self, observed, model, T_init)
        if early is not None:
            return early
        d = model.diameter
        corr, kernel = self.max_corr_rel * d, self.kernel_rel * d
        mpts, mnrm = dense_model_points(model, self.model_points_n)
        T_cam_obj = T_init.copy()
        iters = 0
        rounds = self.visibility_rounds if (self.visible_only or self.direction == "model_to_scene") else 1
        obs_map = self._map(obs, d) if self.direction == "model_to_scene" else None
        for k in range(rounds):
            vis = visible_model_mask(mpts, mnrm, T_cam_obj)
            use_vis = ((self.visible_only and (k > 0 or self.cull_first_stage)) or self.direction == "model_to_scene") \
                and vis.sum() >= self.min_points
            if self.direction == "scene_to_model":
                vmap = self._map(mpts[vis], d) if use_vis else self._model_map(model)
                src, T = obs, invert(T_cam_obj)
            else:
                vmap, src, T = obs_map, (mpts[vis] if use_vis else mpts), T_cam_obj
            n_k = self.max_iterations // rounds + (self.max_iterations % rounds if k == rounds - 1 else 0)
            T, it = self._align(src, vmap, T, corr, kernel, n_k)
            iters += it
            T_cam_obj = invert(T) if self.direction == "scene_to_model" else T
        f, r = fit_stats(obs, model, T_cam_obj, self.fit_inlier_m)
        return T_cam_obj, RefineFit(fitness=f, inlier_rmse=r, iterations=iters)

    def _align(self, src, vmap, T, corr: float, kernel: float, n: int) -> tuple[np.ndarray, int]:
        """Up to ``n`` Gauss-Newton steps of ``src`` onto ``vmap`` from ``T``; (T, steps)."""
        it = 0
        for it in range(1, n + 1):
            # Sophus aborts the process (not an exception) on a rotation that is orthogonal
            # only to float32 precision, as network outputs are: re-project onto SO(3) first.
            T = T.copy()
            T[:3, :3] = project_to_so3(T[:3, :3])
            T_new = np.asarray(self._step.align_points_to_map(src, vmap, T, corr, kernel), dtype=np.float64)
            dT = T_new @ invert(T)
            T = T_new
            rot = np.arccos(np.clip((np.trace(dT[:3, :3]) - 1) / 2, -1.0, 1.0))
            if np.hypot(rot, np.linalg.norm(dT[:3, 3])) < self.convergence:
                break
        return T, it

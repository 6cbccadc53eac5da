"""Open3D ICP refiners: point-to-point, point-to-plane (optionally with a robust kernel) and
multi-scale (a coarse-to-fine schedule of correspondence distances).

Direction: by default the observed points are registered onto the model surface (scene ->
model, source = observed, target = model samples with their exact normals) and the result
inverted. On partial views this holds the pose far better than the usual model -> scene
direction, where the model's hidden side pulls towards the visible surface (measured on real
YCB-Video). ``direction="model_to_scene"`` gives the usual one.

Visible side: the target is the model samples facing the camera at the current estimate
(back-face culling, re-selected between rounds/scales), after a first round against all
samples. Without it the observed face of a thin plate snaps onto the plate's back face
(6 mm bracket: 21/40 perturbed starts recovered without, 40/40 with); from the true pose on
YCB-Video it keeps 99.3 % vs 97.9 % within 0.1 d (point-to-plane).

API: Open3D's legacy ``o3d.pipelines.registration`` and tensor ``o3d.t.pipelines.registration``
are both supported (``api=``). Legacy is the default: on object-sized clouds (500-2000
observed points, 2000-8000 model samples) it took 3-6x less CPU time than the tensor API
for the same iterations (``benchmarks/icp_api.py``). Legacy does not report its iteration
count, so ``RefineFit.iterations`` is the iteration budget there (tensor: the count run).
"""
from __future__ import annotations

import numpy as np
import open3d as o3d

from ..errors import ConfigError
from ..geometry.clouds import open3d_threads
from ..geometry.transforms import check_smoothing, invert
from ..objects.model import ObjectModel
from ..types import RefineFit
from .base import PointRefiner
from .common import dense_model_points, fit_stats, model_cache, prepare_observed, visible_model_mask

_reg = o3d.pipelines.registration
_treg = o3d.t.pipelines.registration

METHODS = ("point_to_point", "point_to_plane")
DIRECTIONS = ("scene_to_model", "model_to_scene")
KERNELS = (None, "tukey", "huber", "cauchy", "gm", "l1")
APIS = ("legacy", "tensor")


class Open3DICPRefiner(PointRefiner):
    """ICP of the observed camera-frame points against the object's surface samples.

    Args (lengths relative to the object diameter ``d`` unless suffixed ``_m``):
        method: "point_to_point" or "point_to_plane".
        max_corr_rel: correspondence distance = max_corr_rel * d (single scale).
        scales: multi-scale schedule, correspondence distances as fractions of d, strictly
            decreasing (e.g. [0.08, 0.03, 0.012]); None = single scale.
        iterations_per_scale: iterations at each scale (len(scales)); default max_iterations each.
        max_iterations: ICP iterations (per scale when multi-scale).
        relative_fitness / relative_rmse: Open3D convergence thresholds.
        kernel: robust kernel for point-to-plane: None, "tukey", "huber", "cauchy", "gm", "l1".
        kernel_k_rel: kernel scale = kernel_k_rel * d (default: half the correspondence distance).
        voxel_m: observed points are voxel-subsampled at this size (m) before ICP (0 = off);
            the default keeps ~500-2000 points on a 5-20 cm part.
        max_points: at most this many observed points (random, seeded) after the voxel grid.
        direction: "scene_to_model" (default) or "model_to_scene".
        visible_only: match only model samples facing the camera at the current pose estimate
            (re-selected before each scale / round): keeps the observed side of a thin plate
            from snapping onto the plate's back face.
        visibility_rounds: single-scale ICP with ``visible_only`` runs in this many rounds
            (iterations split between them), re-selecting the visible samples each round.
        cull_first_stage: with ``visible_only``, whether the first scale / round is culled
            too; False aligns against all samples first (a rough initial pose picks the wrong
            visible side), then culls.
        model_points_n: ICP target = this many points sampled on the mesh (None = the model's
            own samples, ObjectModel.points/normals); point-to-point defaults to a denser target.
        api: "legacy" or "tensor".
        fit_inlier_m: inlier distance (m) of the reported fitness / RMSE (all refiners use 5 mm).
        min_points: fewer observed points than this -> pose returned unchanged with a note.
        seed: subsampling seed.
        smooth_px: the observed depth is averaged over the instance's own pixels in a
            (2 smooth_px + 1)^2 window before back-projection (0 = as measured, 1 = 3 x 3):
            per-pixel sensor noise down by the window's side, edges kept (see
            ``PointRefiner.smooth_px``).
        smooth_min_noise_m: with ``smooth_px``, average only the instances whose per-pixel
            depth noise, estimated from their own pixels, is at least this (m; 0 = always).
        threads: Open3D threads per ICP call (1 = bitwise repeatable: Open3D's multi-threaded
            reductions sum in a run-dependent order; None = Open3D's current count). Each call
            holds the process-wide Open3D lock while its thread count is pinned.
        workers: with ``threads=1``, a frame's hypotheses are refined on this many threads
            (Open3D's ICP releases the GIL; each result is bitwise the serial one). The
            Pipeline sets it to its ``num_threads`` unless the stage's params do.
    """

    name = "icp"

    def __init__(self, method: str = "point_to_plane", max_corr_rel: float = 0.1,
                 scales: list[float] | None = None, iterations_per_scale: list[int] | None = None,
                 max_iterations: int = 20, relative_fitness: float = 1e-6, relative_rmse: float = 1e-6,
                 kernel: str | None = None, kernel_k_rel: float | None = None,
                 voxel_m: float = 0.003, max_points: int | None = 1000,
                 direction: str = "scene_to_model", visible_only: bool = True,
                 visibility_rounds: int = 2, cull_first_stage: bool = False, model_points_n: int | None = None,
                 api: str = "legacy", fit_inlier_m: float = 0.005, min_points: int = 20,
                 seed: int = 0, threads: int | None = 1, workers: int = 1, smooth_px: int = 0,
                 smooth_min_noise_m: float = 0.0,
                 name: str | None = None) -> None:
        if method not in METHODS:
            raise ConfigError(f"icp method {method!r}; expected one of {METHODS}")
        if direction not in DIRECTIONS:
            raise ConfigError(f"icp direction {direction!r}; expected one of {DIRECTIONS}")
        if api not in APIS:
            raise ConfigError(f"icp api {api!r}; expected one of {APIS}")
        if kernel not in KERNELS:
            raise ConfigError(f"icp kernel {kernel!r}; expected one of {KERNELS}")
        if kernel is not None and method != "point_to_plane":
            raise ConfigError("robust kernels are only supported with method='point_to_plane' in Open3D")
        if max_corr_rel <= 0:
            raise ConfigError(f"max_corr_rel must be > 0 (fraction of the diameter), got {max_corr_rel}")
        if scales is not None:
            scales = [float(s) for s in scales]
            if not scales or any(s <= 0 for s in scales) or any(a <= b for a, b in zip(scales, scales[1:])):
                raise ConfigError(f"scales must be positive and strictly decreasing, got {scales}")
            if iterations_per_scale is not None and len(iterations_per_scale) != len(scales):
                raise ConfigError(f"iterations_per_scale has {len(iterations_per_scale)} entries for "
                                  f"{len(scales)} scales; expected one per scale")
        if max_iterations < 1:
            raise ConfigError(f"max_iterations must be >= 1, got {max_iterations}")
        self.method, self.max_corr_rel, self.max_iterations = method, float(max_corr_rel), int(max_iterations)
        self.scales = scales
        self.iterations_per_scale = ([int(i) for i in iterations_per_scale] if iterations_per_scale
                                     else None)
        self.relative_fitness, self.relative_rmse = float(relative_fitness), float(relative_rmse)
        self.kernel, self.kernel_k_rel = kernel, kernel_k_rel
        self.voxel_m, self.max_points = float(voxel_m), max_points
        self.direction, self.visible_only, self.api = direction, bool(visible_only), api
        self.fit_inlier_m, self.min_points, self.seed = float(fit_inlier_m), int(min_points), int(seed)
        self.model_points_n = None if model_points_n is None else int(model_points_n)
        self.visibility_rounds = max(1, int(visibility_rounds))
        self.cull_first_stage = bool(cull_first_stage)
        self.threads = None if threads is None else max(1, int(threads))
        if int(workers) < 1:
            raise ConfigError(f"workers must be >= 1, got {workers}")
        self.smooth_px, self.smooth_min_noise_m = check_smoothing(smooth_px, smooth_min_noise_m, ConfigError)
        self.workers = int(workers) if self.threads == 1 else 1
        if name is not None:
            self.name = name

    # -- registry factories ------------------------------------------------------------------
    @classmethod
    def point_to_point(cls, **kw) -> "Open3DICPRefiner":
        kw.setdefault("method", "point_to_point")
        kw.setdefault("model_points_n", 8000)
        kw.setdefault("name", "icp-p2p")
        return cls(**kw)

    @classmethod
    def point_to_plane(cls, **kw) -> "Open3DICPRefiner":
        kw.setdefault("method", "point_to_plane")
        kw.setdefault("name", "icp-p2l")
        return cls(**kw)

    @classmethod
    def multi_scale(cls, **kw) -> "Open3DICPRefiner":
        """Point-to-plane at 0.1, 0.05 and 0.025 d, 10 iterations each; an instance whose
        per-pixel depth noise is 2.5 mm or more is fitted on its depth averaged over 3 x 3
        of its pixels (``smooth_px=1, smooth_min_noise_m=0.0025``: large gains under strong
        sensor noise, the low-noise default look untouched; neutral on real Kinect frames;
        docs/sensors.md, "Observed depth averaged before ICP")."""
        kw.setdefault("method", "point_to_plane")
        kw.setdefault("scales", [0.1, 0.05, 0.025])
        kw.setdefault("iterations_per_scale", [10, 10, 10])
        kw.setdefault("smooth_px", 1)
        kw.setdefault("smooth_min_noise_m", 0.0025)
        kw.setdefault("name", "icp-multiscale")
        return cls(**kw)

    # -- the work ----------------------------------------------------------------------------
    def _schedule(self, d: float) -> list[tuple[float, int]]:
        if self.scales is None:
            return [(self.max_corr_rel * d, self.max_iterations)]
        its = self.iterations_per_scale or [self.max_iterations] * len(self.scales)
        return [(s * d, n) for s, n in zip(self.scales, its)]

    def _stages(self, d: float) -> list[tuple[float, int]]:
        """(correspondence distance m, iterations) per ICP call. With ``visible_only`` a single
        scale is split into ``visibility_rounds`` calls so the visible set follows the pose."""
        sched = self._schedule(d)
        if self.visible_only and self.scales is None and self.visibility_rounds > 1:
            corr, n = sched[0]
            k = self.visibility_rounds
            sched = [(corr, max(1, n // k))] * k
        return sched

    def refine_points(self, observed: np.ndarray, model: ObjectModel, T_init: np.ndarray
                      ) -> tuple[np.ndarray, RefineFit]:
        """``observed`` (N, 3) camera-frame points (m), ``T_init`` 4x4 T_cam_obj. Returns the
        refined T_cam_obj and a RefineFit (fitness at ``fit_inlier_m``, RMSE m, iterations;
        with the legacy API, which does not report its count, the iteration budget)."""
        obs, T_init, early = prepare_observed(self, observed, model, T_init)
        if early is not None:
            return early
        mpts_all, mnrm_all = dense_model_points(model, self.model_points_n)
        T_cam_obj = T_init.copy()
        iters = 0
        with open3d_threads(self.threads):  # pinned once for all the scales / rounds
            for k, (corr, n) in enumerate(self._stages(model.diameter)):
                mpts, mnrm, full = mpts_all, mnrm_all, True
                if self.visible_only and (k > 0 or self.cull_first_stage):
                    vis = visible_model_mask(mpts_all, mnrm_all, T_cam_obj)
                    if vis.sum() >= self.min_points:
                        mpts, mnrm, full = mpts_all[vis], mnrm_all[vis], False
                T_cam_obj, it = self._icp(obs, mpts, mnrm, T_cam_obj, corr, n, model, cacheable=full)
                iters += it
        f, r = fit_stats(obs, model, T_cam_obj, self.fit_inlier_m)
        return T_cam_obj, RefineFit(fitness=f, inlier_rmse=r, iterations=iters)

    def _icp(self, obs, mpts, mnrm, T_cam_obj, corr: float, n: int, model: ObjectModel,
             cacheable: bool) -> tuple[np.ndarray, int]:
        """One ICP call at correspondence distance ``corr`` (m), ``n`` iterations (the caller
        holds ``open3d_threads``)."""
        run = self._run_legacy if self.api == "legacy" else self._run_tensor
        if self.direction == "scene_to_model":
            T, it = run(obs, mpts, mnrm, invert(T_cam_obj), corr, n, model,
                        cache_target=cacheable)  # source = observed, T = T_obj_cam
            return invert(T), it
        return run(mpts, obs, None, T_cam_obj, corr, n, model, cache_target=False)

    def _kernel_k(self, corr: float, d: float) -> float:
        return self.kernel_k_rel * d if self.kernel_k_rel is not None else 0.5 * corr

    # legacy ----------------------------------------------------------------------------------
    def _legacy_target(self, dst, dst_n, model, cached: bool, corr: float):
        if cached:
            c = model_cache(model)
            key = ("o3d_legacy", self.model_points_n)
            if key not in c:
                c[key] = _legacy_cloud(dst, dst_n)
            return c[key]
        pcd = _legacy_cloud(dst, dst_n)
        if dst_n is None and self.method == "point_to_plane":
            # Observed target: normals from the local neighbourhood, facing the camera.
            pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=max(3 * self.voxel_m, corr), max_nn=20))
            pcd.orient_normals_towards_camera_location(np.zeros(3))
        return pcd

    def _legacy_estimation(self, corr: float, d: float):
        if self.method == "point_to_point":
            return _reg.TransformationEstimationPointToPoint()
        if self.kernel is None:
            return _reg.TransformationEstimationPointToPlane()
        return _reg.TransformationEstimationPointToPlane(_legacy_kernel(self.kernel, self._kernel_k(corr, d)))

    def _run_legacy(self, src, dst, dst_n, T0, corr, n, model, cache_target: bool):
        source = _legacy_cloud(src, None)
        target = self._legacy_target(dst, dst_n, model, cache_target, corr)
        crit = _reg.ICPConvergenceCriteria(self.relative_fitness, self.relative_rmse, n)
        res = _reg.registration_icp(source, target, corr, T0, self._legacy_estimation(corr, model.diameter), crit)
        return np.asarray(res.transformation, dtype=np.float64), n

    # tensor ----------------------------------------------------------------------------------
    def _tensor_estimation(self, corr: float, d: float):
        if self.method == "point_to_point":
            return _treg.TransformationEstimationPointToPoint()
        if self.kernel is None:
            return _treg.TransformationEstimationPointToPlane()
        rk = _treg.robust_kernel.RobustKernel(_tensor_kernel_method(self.kernel), self._kernel_k(corr, d))
        return _treg.TransformationEstimationPointToPlane(rk)

    def _run_tensor(self, src, dst, dst_n, T0, corr, n, model, cache_target: bool):
        source = _tensor_cloud(src, None)
        if cache_target:
            c = model_cache(model)
            key = ("o3d_tensor", self.model_points_n)
            if key not in c:
                c[key] = _tensor_cloud(dst, dst_n)
            target = c[key]
        else:
            target = _tensor_cloud(dst, dst_n)
            if dst_n is None and self.method == "point_to_plane":
                target.estimate_normals(max_nn=20, radius=max(3 * self.voxel_m, corr))
                target.orient_normals_towards_camera_location(o3d.core.Tensor(np.zeros(3)))
        crit = _treg.ICPConvergenceCriteria(self.relative_fitness, self.relative_rmse, n)
        res = _treg.icp(source, target, corr, o3d.core.Tensor(T0), self._tensor_estimation(corr, model.diameter), crit)
        return res.transformation.numpy().astype(np.float64), int(res.num_iterations)


def _legacy_cloud(pts: np.ndarray, nrm: np.ndarray | None) -> o3d.geometry.PointCloud:
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(pts, dtype=np.float64)))
    if nrm is not None:
        pcd.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(nrm, dtype=np.float64))
    return pcd


def _tensor_cloud(pts: np.ndarray, nrm: np.ndarray | None) -> o3d.t.geometry.PointCloud:
    pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.ascontiguousarray(pts, dtype=np.float64)))
    if nrm is not None:
        pcd.point.normals = o3d.core.Tensor(np.ascontiguousarray(nrm, dtype=np.float64))
    return pcd


def _legacy_kernel(name: str, k: float):
    return {"tukey": _reg.TukeyLoss, "huber": _reg.HuberLoss, "cauchy": _reg.CauchyLoss,
            "gm": _reg.GMLoss, "l1": lambda k: _reg.L1Loss()}[name](k)


def _tensor_kernel_method(name: str):
    M = _treg.robust_kernel.RobustKernelMethod
    return {"tukey": M.TukeyLoss, "huber": M.HuberLoss, "cauchy": M.CauchyLoss,
            "gm": M.GMLoss, "l1": M.L1Loss}[name]

"""Per-instance errors of the profiler's estimates against ground truth, computed where the
frame's pipeline ran or in a metric worker process (same function, same values).

``MetricContext`` holds what the metrics need, built once per process (object library, per
model its symmetries, ``metrics.PreparedModel`` and ray-casting scene); ``score_task`` scores
one frame's ``MetricTask``. BOP errors follow bop_toolkit: MSSD / MSPD over the model's mesh
vertices with continuous symmetries discretised into ``metrics.BOP_N_CONTINUOUS`` steps, VSD
with the dataset's delta (``metrics.vsd_delta_m``); ADD / ADD-S / 2D projection use the
model's surface points.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable

import numpy as np

from ..errors import CellPoseError
from ..types import CameraIntrinsics, Frame
from . import metrics as M

if TYPE_CHECKING:
    from ..objects.model import ObjectLibrary

INIT_ERROR_KEYS = ("add_s_m", "mssd_m", "re_deg", "te_m")
BOP_ERROR_KEYS = ("mssd_m", "mspd_px", "vsd")


def describe_error(e: BaseException) -> str:
    """"ErrorType: message" (first line), the reason string used everywhere in reports."""
    msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
    return f"{type(e).__name__}: {msg}" if msg else type(e).__name__


def dataset_name_split(root: str) -> tuple[str, str]:
    """(dataset name, split) guessed from a BOP path, for bop_toolkit file names and the
    dataset's VSD delta."""
    from ..data.bop import SPLIT_PREFERENCE

    p = Path(root).resolve()
    if (p / "scene_camera.json").is_file():  # a scene folder
        return p.parent.parent.name or "dataset", p.parent.name or "test"
    if p.name in SPLIT_PREFERENCE or p.name.startswith(("test", "val", "train")):
        return p.parent.name or "dataset", p.name
    for s in SPLIT_PREFERENCE:
        if (p / s).is_dir():
            return p.name, s
    return p.name or "dataset", "test"


class MetricContext:
    """What the metrics need, built once per process: the config, the object library and, per
    model on first use, its symmetries, PreparedModels, mesh arrays, hull vertices and
    ray-casting scene. A metric worker process holds only this; ``profiling.stages.Stages``
    adds the pipeline.

    cfg: the ProfileConfig (objects, dataset, bop_metrics, vsd_stride, num_threads are read).
    library: the loaded library of ``cfg.objects`` (default: loaded here, without grasps)."""

    def __init__(self, cfg: Any, library: "ObjectLibrary | None" = None) -> None:
        from ..objects.library import load_library

        self.cfg = cfg
        self.library = library if library is not None else load_library(cfg.objects, with_grasps=False)
        self.vsd_delta_m = M.vsd_delta_m(dataset_name_split(cfg.dataset)[0])
        self._syms: dict[tuple[str, int], np.ndarray] = {}
        self._prepared: dict[tuple[str, bool], Any] = {}
        self._mesh_arrays: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._box_verts: dict[str, np.ndarray] = {}

    def symmetries(self, model, n_continuous: int = 36) -> np.ndarray:
        """(S, 4, 4) symmetry transforms, continuous ones sampled at ``n_continuous`` angles."""
        key = (model.name, int(n_continuous))
        if key not in self._syms:
            from ..geometry.symmetry import symmetry_transforms

            self._syms[key] = symmetry_transforms(model, n_continuous=n_continuous)
        return self._syms[key]

    def prepared(self, model, bop: bool = False):
        """metrics.PreparedModel, built once per model and shared by every frame and combination:
        ``bop=False`` of the model's surface points (ADD, ADD-S, 2D projection), ``bop=True`` of
        its mesh vertices with BOP's symmetry discretisation (MSSD, MSPD as bop_toolkit)."""
        key = (model.name, bool(bop))
        if key not in self._prepared:
            if bop:
                pts, syms = self.mesh_arrays(model)[0], self.symmetries(model, M.BOP_N_CONTINUOUS)
            else:
                pts = model.points if len(model.points) else self.mesh_arrays(model)[0]
                syms = self.symmetries(model)
            self._prepared[key] = M.PreparedModel(pts, syms)
        return self._prepared[key]

    def mesh_arrays(self, model) -> tuple[np.ndarray, np.ndarray]:
        if model.name not in self._mesh_arrays:
            self._mesh_arrays[model.name] = (np.asarray(model.mesh.vertices, dtype=np.float64),
                                             np.asarray(model.mesh.faces, dtype=np.uint32))
        return self._mesh_arrays[model.name]

    def box_vertices(self, model) -> np.ndarray:
        """The mesh vertices on its convex hull: the projected box of a model in front of the
        camera is the same over these (a perspective projection of a convex polytope takes its
        extremes at vertices) and costs a fraction of the full vertex set."""
        if model.name not in self._box_verts:
            from scipy.spatial import ConvexHull, QhullError

            v, _ = self.mesh_arrays(model)
            try:
                self._box_verts[model.name] = v[ConvexHull(v).vertices]
            except (QhullError, ValueError):  # flat or degenerate mesh: all vertices
                self._box_verts[model.name] = v
        return self._box_verts[model.name]

    def raycast_scene(self, model):
        """Open3D RaycastingScene of the model in its object frame (BVH built once per mesh,
        ``render.model_crop.mesh_scene``)."""
        from ..render.model_crop import mesh_scene

        return mesh_scene(model.mesh)


def _crop_render(scene, T: np.ndarray, K, box: tuple[int, int, int, int], stride: int = 1,
                 nthreads: int = 0) -> np.ndarray:
    """Depth float32 m (0 = no hit) of a model alone at T (T_cam_obj) on the pixels
    ``v0:v1:stride, u0:u1:stride`` of image K. ``scene`` is the model's RaycastingScene in its
    *object* frame (built once per model): rays are moved into the object frame instead of
    moving the mesh, and only the box is cast, which keeps VSD cheap. ``nthreads``: Open3D
    ray-casting threads (0 = all cores)."""
    import open3d.core as o3c

    from ..render.raycast import pixel_xy

    u0, v0, u1, v1 = box
    xu, yv = pixel_xy(K)
    x, y = xu[u0:u1:stride], yv[v0:v1:stride]  # camera-frame ray (x, y, 1)
    if x.size == 0 or y.size == 0:
        return np.zeros((y.size, x.size), np.float32)
    R, t = T[:3, :3], T[:3, 3]
    rays = np.empty((y.size, x.size, 6), np.float32)
    rays[..., :3] = -R.T @ t  # camera centre in the object frame
    for j in range(3):  # R^T (x, y, 1); rigid motion keeps |d|, so t_hit stays the camera-frame z
        rays[..., 3 + j] = (x[None, :] * R[0, j] + y[:, None] * R[1, j]) + R[2, j]
    hit = scene.cast_rays(o3c.Tensor(rays), nthreads=nthreads)["t_hit"].numpy()
    return np.where(np.isfinite(hit), hit, np.float32(0.0))


def _proj_box(verts: np.ndarray, T: np.ndarray, K, stride: int = 1) -> tuple[int, int, int, int]:
    """Pixel box (u0, v0, u1, v1), end exclusive, of the model projected at T; u0, v0 aligned
    to multiples of ``stride`` so boxes of one image share a pixel grid."""
    from ..render.model_crop import points_box

    box = points_box(verts @ T[:3, :3].T + T[:3, 3], K, margin_px=1)
    if box is None:
        return (0, 0, 0, 0)
    u0, v0, u1, v1 = box
    u0, v0 = u0 - u0 % stride, v0 - v0 % stride
    return (u0, v0, u1, v1) if (u1 > u0 and v1 > v0) else (0, 0, 0, 0)


def _overlap(a: tuple, b: tuple) -> bool:
    return max(a[0], b[0]) < min(a[2], b[2]) and max(a[1], b[1]) < min(a[3], b[3])


def _union(a: tuple, b: tuple) -> tuple[int, int, int, int]:
    if a[2] <= a[0]:
        return b
    if b[2] <= b[0]:
        return a
    return (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))


def _n(a: int, b: int, s: int) -> int:
    return max(0, -(-(b - a) // s))  # len(range(a, b, s))


def _paste(d: np.ndarray, box: tuple, into: tuple, s: int = 1) -> np.ndarray:
    out = np.zeros((_n(into[1], into[3], s), _n(into[0], into[2], s)), np.float32)
    if d.size:
        r, c = (box[1] - into[1]) // s, (box[0] - into[0]) // s
        out[r:r + d.shape[0], c:c + d.shape[1]] = d
    return out


def instance_errors(ctx: MetricContext, model, T_e: np.ndarray, T_g: np.ndarray, frame: "Frame | MetricTask",
                gt_render: dict | None, bop: bool, keys: Iterable[str] | None = None) -> dict[str, Any]:
    """All per-instance errors of estimate T_e against ground truth T_g (both T_cam_obj).

    Keys: add_m, adds_m, add_s_m (ADD-S if the object is ADD-S-scored, else ADD), re_deg,
    te_m, re_sym_deg / te_sym_m (to the closest symmetric GT pose; = re/te without
    symmetries), proj_px, mssd_m and mspd_px (BOP's: mesh vertices, BOP symmetry steps), and
    with ``bop`` vsd (one error in [0, 1] per metrics.VSD_TAUS; the only error that renders). ``keys``: compute only these (e.g.
    INIT_ERROR_KEYS), default all.

    ``gt_render`` (a per-frame dict of this GT instance, shared across combinations) caches
    what depends only on the GT pose: its VSD render, the GT-posed symmetric model points and
    their projections (metrics.PreparedGT), and the errors of every estimate already scored
    (keyed by the exact pose bytes), so an estimate identical to an earlier one (the ``none``
    refiner, a refiner that returned its input, the initial pose) is scored once. Errors are
    deterministic functions of (T_e, T_g), so sharing changes no value."""
    want = set(keys) if keys is not None else None
    T_e = np.ascontiguousarray(T_e, dtype=np.float64)
    T_g = np.asarray(T_g, dtype=np.float64)
    memo = None
    if gt_render is not None:
        memo = gt_render.setdefault("errors", {})
        hit = memo.get(T_e.tobytes())
        # memo entries are full error sets (with "vsd" when computed with bop)
        if hit is not None and (want is not None or not bop or "vsd" in hit):
            return {k: (list(v) if isinstance(v, list) else v) for k, v in hit.items()
                    if want is None or k in want}
    pm, pb = ctx.prepared(model), ctx.prepared(model, bop=True)
    K = frame.intrinsics
    if gt_render is not None and "prep" in gt_render:
        gp, gb = gt_render["prep"]
    else:
        gp, gb = pm.gt(T_g[:3, :3], T_g[:3, 3], K), pb.gt(T_g[:3, :3], T_g[:3, 3], K)
        if gt_render is not None:
            gt_render["prep"] = (gp, gb)
    Re, te, Rg, tg = T_e[:3, :3], T_e[:3, 3], T_g[:3, :3], T_g[:3, 3]
    r_deg, t_m = M.re_te(Re, te, Rg, tg)
    out: dict[str, Any] = {"re_deg": float(r_deg), "te_m": float(t_m)}
    if want is not None and not (want - set(INIT_ERROR_KEYS)):
        # initial-pose errors: only what the refinement study needs
        out["mssd_m"] = gb.mssd(Re, te)
        out["add_s_m"] = pm.adds(Re, te, Rg, tg) if model.adds_symmetric else pm.add(Re, te, Rg, tg)
        return {k: v for k, v in out.items() if k in want}
    # add, adds and (symmetric objects: against the closest symmetric GT pose) proj on the surface points
    out.update(gp.point_errors(Re, te, symmetric_proj=bool(model.adds_symmetric), bop=False))
    out["mssd_m"] = gb.mssd(Re, te)
    if K is not None:
        out["mspd_px"] = gb.mspd(Re, te)
    out["add_s_m"] = out["adds_m"] if model.adds_symmetric else out["add_m"]
    if model.is_symmetric:  # rotation / translation error to the closest symmetric GT pose (for 5 deg 5 cm)
        from ..geometry.symmetry import symmetric_pose_distance

        r_sym, t_sym = symmetric_pose_distance(T_e, T_g, model, syms=pm.syms)
        out["re_sym_deg"], out["te_sym_m"] = float(np.rad2deg(r_sym)), float(t_sym)
    else:
        out["re_sym_deg"], out["te_sym_m"] = out["re_deg"], out["te_m"]
    if bop:
        out["vsd"] = _vsd(ctx, model, T_e, T_g, frame, gt_render)
    if memo is not None:
        memo[T_e.tobytes()] = out
    return {k: (list(v) if isinstance(v, list) else v) for k, v in out.items() if want is None or k in want}


def _vsd(ctx: MetricContext, model, T_e, T_g, frame: "Frame | MetricTask", gt_render: dict | None
         ) -> list[float] | None:
    """BOP VSD errors (one per metrics.VSD_TAUS) on the boxes around both poses; with
    ``vsd_stride`` s > 1 on every s-th pixel of them (an s^2 cheaper estimate of the same ratio).

    Same values as metrics.vsd on whole-image renders, for less work: pixels outside both boxes
    have no surface in either render; boxes that do not overlap leave no pixel visible in both,
    so every error is 1 and nothing is rendered; the GT box and render are cached in
    ``gt_render`` and stand in for an estimate exactly at the GT pose; only pixels with a surface
    in either render are compared."""
    if frame.depth is None:
        return None
    s = max(1, int(ctx.cfg.vsd_stride))
    verts = ctx.box_vertices(model)
    K = frame.intrinsics
    gt_render = {} if gt_render is None else gt_render
    if "box" not in gt_render:
        gt_render["box"] = _proj_box(verts, T_g, K, s)
    box_g = gt_render["box"]
    box_e = _proj_box(verts, T_e, K, s)
    if not _overlap(box_g, box_e):
        return [1.0] * len(M.VSD_TAUS)
    scene, nt = ctx.raycast_scene(model), ctx.cfg.num_threads
    if "depth" not in gt_render:
        gt_render["depth"] = _crop_render(scene, T_g, K, box_g, s, nt)
    d_g = gt_render["depth"]
    d_e = d_g if np.array_equal(T_e, T_g) else _crop_render(scene, T_e, K, box_e, s, nt)
    box = _union(box_g, box_e)
    d_e, d_g = _paste(d_e, box_e, box, s), _paste(d_g, box_g, box, s)
    r, c = np.nonzero((d_e > 0) | (d_g > 0))
    # distances along each pixel's ray, as metrics.vsd computes them with the (strided) crop's intrinsics
    cx, cy = (K.cx - box[0]) / s, (K.cy - box[1]) / s
    x = (np.arange(d_e.shape[1]) - cx) / (K.fx / s)
    y = (np.arange(d_e.shape[0]) - cy) / (K.fy / s)
    f = np.sqrt(x[c] * x[c] + y[r] * y[r] + 1.0)
    test = frame.depth[box[1]:box[3]:s, box[0]:box[2]:s][r, c]
    errs = M.vsd_from_distances(d_e[r, c].astype(np.float64) * f, d_g[r, c].astype(np.float64) * f,
                                test.astype(np.float64) * f, model.diameter, M.VSD_TAUS, ctx.vsd_delta_m)
    return [float(e) for e in errs]


@dataclass
class MetricJob:
    """The errors of one detected GT instance: estimate ``T_e`` and initial pose ``T_init``
    ((4, 4) T_cam_obj, m; None when the pose came from the pipeline's fallback second opinion,
    whose input the profiler does not see) against GT instance ``gt_index``. ``init_key`` =
    (estimator label, gt_index, hypothesis index) names the initial pose, scored once per frame."""

    gt_index: int
    T_e: np.ndarray
    T_init: np.ndarray | None
    init_key: tuple[str, int, int]
    bop_only: bool = False  # only BOP_ERROR_KEYS: an estimate against a BOP target of its object


@dataclass
class MetricTask:
    """Everything the metrics of one frame need, sent as is to a metric worker: ``depth``
    (H, W) float32 m of the frame (None without VSD), its intrinsics, the GT instances
    gt_index -> (obj_id, (4, 4) T_cam_obj) and the jobs in record order."""

    depth: np.ndarray | None
    intrinsics: CameraIntrinsics
    gt: dict[int, tuple[int, np.ndarray]]
    jobs: list[MetricJob] = field(default_factory=list)


def score_task(ctx: MetricContext, task: MetricTask) -> tuple[list[dict], float]:
    """Errors of every job of ``task``, in order, and the time they took (ms). Each outcome
    has ``errors`` and ``init_errors`` (instance_errors dicts) or, when a metric raised a
    CellPoseError, ``failure`` (the reason) and whatever was computed before. The same
    function runs in the pipeline's process and in metric workers, so values are identical."""
    t0 = time.perf_counter()
    gt_renders: dict[int, dict] = {gi: {} for gi in task.gt}  # per GT instance, shared by its estimates
    init_cache: dict[tuple[str, int, int], dict] = {}
    out = []
    for j in task.jobs:
        obj_id, T_g = task.gt[j.gt_index]
        model, cache = ctx.library[obj_id], gt_renders[j.gt_index]
        res: dict[str, Any] = {}
        try:
            res["errors"] = instance_errors(ctx, model, j.T_e, T_g, task, cache, ctx.cfg.bop_metrics,
                                            BOP_ERROR_KEYS if j.bop_only else None)
            if j.T_init is not None:
                if j.init_key not in init_cache:  # same initial pose for every refiner: once
                    init_cache[j.init_key] = instance_errors(ctx, model, j.T_init, T_g, task, cache, False,
                                                             INIT_ERROR_KEYS)
                res["init_errors"] = init_cache[j.init_key]
        except CellPoseError as e:
            res["failure"] = f"metrics: {describe_error(e)}"
        out.append(res)
    return out, (time.perf_counter() - t0) * 1e3


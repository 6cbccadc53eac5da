"""Paired accuracy-vs-latency profiler: every (estimator, refiner[, iterations]) combination
on the same frames and the same initial hypotheses.

Per frame (``profile_sample``)::

    segment once (GT masks or the classical segmenter)
    for each estimator:   hypotheses H = estimate(frame)          (timed once)
        for each refiner (x iterations): refine(copy of H)        (timed per combination)
            -> estimates assigned to GT instances, BOP CSV rows, failures
    errors vs ground truth per GT instance (``score_task``)

The errors are computed in this process, or (serial engine, ``metric_workers`` >= 1) in a
metric worker process while this one runs the next frame's pipeline (``pipeline_sample``,
``score_task`` there, ``finish_frame``); the values are the same.

Pairing is checked, not assumed: each instance record carries ``init_hash``, a hash of the
initial pose the refiner received (``pose_hash``); the estimator's hypotheses are re-hashed
after every refiner so a refiner that mutates its input is caught.

Determinism: before every stage call the numpy / random / Open3D / torch seeds are set from
``(seed, scene_id, im_id, stage label)``, so results do not depend on frame order, on which
combinations are run, on resuming or on the engine (serial or Ray).

Records (plain JSON-able dicts, appended to ``cache.jsonl`` in the output folder, which makes a
run resumable): one ``{"type": "result"}`` per (frame, combination) and one
``{"type": "frame"}`` per frame with its wall time split into pipeline stages, metric
computation and the rest (the profiler's own bookkeeping): ``wall_ms`` (this process's time
on the frame, metrics included only when computed here), ``stage_ms``, ``metrics_ms`` (where
they ran), ``metrics_in_worker``, ``metrics_wait_ms`` (time blocked on a metric worker),
``load_ms``, ``rss_mb``, ``peak_rss_mb``, ``pid``. ``cellpose6d.eval.report`` turns them into
summary.json / per_instance.csv / BOP CSVs / report.html.

Stage names: registry names (``cellpose6d.registry``), a ``"module:attr"`` factory path, or
the oracle estimators handled here: ``gt`` (ground-truth poses; "ICP from GT" = what the
sensor noise allows) and ``gt-perturb`` (GT rotated by ``rot_deg`` about a random axis and
shifted by ``trans_m`` in a random direction, ``samples`` hypotheses per instance; the
refinement-basin study uses it).
"""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import inspect
import json
import os
import random
import resource
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable

import numpy as np

from ..errors import CellPoseError, ConfigError, StageError
from ..types import CameraIntrinsics, Frame, Hypothesis, Instance

if TYPE_CHECKING:
    from ..objects.model import ObjectLibrary

CACHE_VERSION = 1
ORACLES = ("gt", "gt-perturb")
# Keyword names under which refiners take their iteration budget (ICP max_iterations, learned M).
ITERATION_PARAMS = ("max_iterations", "max_iteration", "iterations", "n_iterations", "num_iterations", "M")
MASK_MATCH_IOU = 0.5


# ----------------------------------------------------------------------------------------
# configuration
# ----------------------------------------------------------------------------------------
@dataclass
class StageSpec:
    """A stage to profile: registry ``name`` (or "module:attr", or an oracle), keyword
    ``params``, and the ``label`` used in combination keys (defaults to ``name``; give
    distinct labels to profile one stage with several parameter sets)."""

    name: str
    params: dict[str, Any] = field(default_factory=dict)
    label: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ConfigError(f"stage name must be a non-empty string, got {self.name!r}")
        self.params = dict(self.params or {})
        self.label = self.label or self.name
        if "/" in self.label or "@" in self.label:
            raise ConfigError(f"stage label {self.label!r} must not contain '/' or '@' (used in combination keys)")

    @classmethod
    def coerce(cls, s: "StageSpec | str | dict") -> "StageSpec":
        if isinstance(s, StageSpec):
            return s
        if isinstance(s, str):
            return cls(s)
        if isinstance(s, dict):
            unknown = set(s) - {"name", "params", "label"}
            if unknown or "name" not in s:
                raise ConfigError(f"stage spec {s!r}: expected keys name, params, label")
            return cls(s["name"], s.get("params", {}), s.get("label", ""))
        raise ConfigError(f"stage spec must be a name, dict or StageSpec, got {type(s).__name__}")


@dataclass(frozen=True)
class Combination:
    """One profiled configuration; ``key`` = "estimator/refiner" or "estimator/refiner@N"."""

    estimator: str
    refiner: str
    iterations: int | None = None

    @property
    def key(self) -> str:
        k = f"{self.estimator}/{self.refiner}"
        return k if self.iterations is None else f"{k}@{self.iterations}"

    @classmethod
    def parse(cls, key: str) -> "Combination":
        est, rest = key.split("/", 1)
        if "@" in rest:
            ref, it = rest.split("@", 1)
            return cls(est, ref, int(it))
        return cls(est, rest, None)


@dataclass
class ProfileConfig:
    """What to profile.

    Attributes:
        dataset: BOP dataset / split / scene folder.
        objects: object library spec (``load_library``: "builtin", a BOP models dir, ...).
        estimators / refiners: StageSpec (or names).
        masks: "gt" (given ground-truth visible masks) or "auto" (classical segmenter).
        iterations: iteration budgets applied to refiners that take one (None = defaults).
        max_frames: evenly spaced subset of at most this many frames (None = all).
        seed: base seed of every random choice.
        visib_min: headline metrics use GT instances with visib_fract >= this.
        bop_metrics: compute VSD (renders the model twice) and so BOP AR; MSSD / MSPD are
            always computed.
        vsd_stride: VSD on every n-th pixel (1 = exact BOP; 2 = 4x fewer rays, ~1e-2 error).
        num_threads: torch / Open3D threads per worker process.
        metric_workers: serial engine: processes computing the metrics of frame k while the
            pipeline runs frame k+1 (0 = in the pipeline's process; None = 1 when this process
            may use more CPUs than ``num_threads``, else 0). Values do not depend on it.
        cell: optional cell YAML (bin/table geometry for the classical segmenter).
        segmenter_params: parameters of the segmenter.
        min_mask_px: GT instances with fewer visible pixels are not given to the pipeline
            (they are still counted, as misses, in the metrics).
    """

    dataset: str
    objects: str
    estimators: list[StageSpec] = field(default_factory=lambda: [StageSpec("fpfh")])
    refiners: list[StageSpec] = field(default_factory=lambda: [StageSpec(n) for n in
                                                               ("none", "icp-p2p", "icp-p2l", "kiss")])
    masks: str = "gt"
    iterations: list[int] | None = None
    max_frames: int | None = None
    seed: int = 0
    visib_min: float = 0.3
    bop_metrics: bool = True
    vsd_stride: int = 1
    num_threads: int = 1
    cell: str | None = None
    segmenter_params: dict[str, Any] = field(default_factory=dict)
    min_mask_px: int = 1
    device: str = "cpu"
    metric_workers: int | None = None

    def __post_init__(self) -> None:
        self.dataset, self.objects = str(self.dataset), str(self.objects)
        self.estimators = [StageSpec.coerce(s) for s in self.estimators]
        self.refiners = [StageSpec.coerce(s) for s in self.refiners]
        if not self.estimators or not self.refiners:
            raise ConfigError("need at least one estimator and one refiner to profile")
        for kind, specs in (("estimator", self.estimators), ("refiner", self.refiners)):
            labels = [s.label for s in specs]
            if len(set(labels)) != len(labels):
                raise ConfigError(f"{kind} labels must be unique, got {labels}")
        if self.masks not in ("gt", "auto"):
            raise ConfigError(f"masks must be 'gt' or 'auto', got {self.masks!r}")
        if self.iterations is not None:
            its = [int(i) for i in self.iterations]
            if not its or any(i < 1 for i in its):
                raise ConfigError(f"iterations must be positive integers, got {self.iterations}")
            self.iterations = sorted(set(its))
        if self.max_frames is not None and int(self.max_frames) < 1:
            raise ConfigError(f"max_frames must be >= 1, got {self.max_frames}")
        if self.metric_workers is not None and int(self.metric_workers) < 0:
            raise ConfigError(f"metric_workers must be >= 0, got {self.metric_workers}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ProfileConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"profile config: unknown keys {sorted(unknown)}; expected some of {sorted(known)}")
        return cls(**d)

    def fingerprint(self) -> str:
        """Hash of the settings shared by every (frame, combination) result. Stages, iterations,
        max_frames, visib_min (summary only), threads and metric workers are left out: a resumed
        run may add combinations or frames; stage parameters are checked per label
        (``stage_fingerprints``)."""
        d = self.to_dict()
        for k in ("estimators", "refiners", "iterations", "max_frames", "num_threads", "visib_min",
                  "metric_workers"):
            d.pop(k)
        return hashlib.sha1(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]

    def stage_fingerprints(self) -> dict[str, list]:
        """"estimator:LABEL" / "refiner:LABEL" -> [name, params]."""
        out = {f"estimator:{s.label}": [s.name, s.params] for s in self.estimators}
        out.update({f"refiner:{s.label}": [s.name, s.params] for s in self.refiners})
        return json.loads(json.dumps(out, sort_keys=True, default=str))

    def combinations(self) -> list[Combination]:
        """All combinations, estimator-major, in the configured order."""
        out = []
        for e in self.estimators:
            for r in self.refiners:
                its = self.iterations if (self.iterations and iteration_param(r) is not None) else [None]
                out.extend(Combination(e.label, r.label, it) for it in its)
        return out

    def spec(self, kind: str, label: str) -> StageSpec:
        specs = self.estimators if kind == "estimator" else self.refiners
        for s in specs:
            if s.label == label:
                return s
        raise ConfigError(f"no {kind} labelled {label!r}")


# ----------------------------------------------------------------------------------------
# stage construction
# ----------------------------------------------------------------------------------------
def resolve_factory(kind: str, name: str) -> Callable[..., Any]:
    """Registry name or ``"module:attr"`` -> factory (imports the module)."""
    if ":" in name:
        import importlib

        mod, attr = name.split(":", 1)
        obj: Any = importlib.import_module(mod)
        for part in attr.split("."):
            obj = getattr(obj, part)
        return obj
    from .. import registry

    return registry.resolve(kind, name)


def _factory_params(factory: Callable[..., Any]) -> set[str]:
    """Keyword names a factory accepts; for ``cls.classmethod(**kw)`` factories, those of the class."""
    names: set[str] = set()
    targets = [factory]
    owner = getattr(factory, "__self__", None)
    if isinstance(owner, type):
        targets.append(owner.__init__)
    elif isinstance(factory, type):
        targets = [factory.__init__]
    for t in targets:
        try:
            names |= {p.name for p in inspect.signature(t).parameters.values()
                      if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)}
        except (TypeError, ValueError):
            pass
    return names - {"self", "cls"}


def iteration_param(spec: StageSpec) -> str | None:
    """The keyword under which refiner ``spec`` takes its iteration budget, or None.

    A refiner whose module cannot be imported yet (e.g. not installed) has none; its creation
    error is reported when the run builds it."""
    if spec.name == "none":
        return None
    try:
        names = _factory_params(resolve_factory("refiner", spec.name))
    except Exception:  # noqa: BLE001 - reported at build time
        return None
    return next((p for p in ITERATION_PARAMS if p in names), None)


def describe_error(e: BaseException) -> str:
    """"ErrorType: message" (first line), the reason string used everywhere in reports."""
    msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
    return f"{type(e).__name__}: {msg}" if msg else type(e).__name__


class MetricContext:
    """What the metrics need, built once per process: the config, the object library and, per
    model on first use, its symmetries, metrics.PreparedModel, mesh arrays, hull vertices and
    ray-casting scene. A metric worker process holds only this; ``Stages`` adds the pipeline.

    library: the loaded library of ``cfg.objects`` (default: loaded here, without grasps)."""

    def __init__(self, cfg: ProfileConfig, library: "ObjectLibrary | None" = None) -> None:
        from ..objects.library import load_library

        self.cfg = cfg
        self.library = library if library is not None else load_library(cfg.objects, with_grasps=False)
        self._syms: dict[str, np.ndarray] = {}
        self._prepared: dict[str, Any] = {}
        self._mesh_arrays: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._box_verts: dict[str, np.ndarray] = {}
        self._scenes: dict[str, Any] = {}

    def symmetries(self, model) -> np.ndarray:
        if model.name not in self._syms:
            from ..geometry.symmetry import symmetry_transforms

            self._syms[model.name] = symmetry_transforms(model)
        return self._syms[model.name]

    def prepared(self, model):
        """metrics.PreparedModel of the model's points and symmetries (KD-tree, symmetric copies),
        built once per model and shared by every frame and combination."""
        if model.name not in self._prepared:
            from .metrics import PreparedModel

            pts = model.points if len(model.points) else np.asarray(model.mesh.vertices)
            self._prepared[model.name] = PreparedModel(pts, self.symmetries(model))
        return self._prepared[model.name]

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
        """Open3D RaycastingScene of the model in its object frame (BVH built once)."""
        if model.name not in self._scenes:
            import open3d as o3d
            import open3d.core as o3c

            v, f = self.mesh_arrays(model)
            sc = o3d.t.geometry.RaycastingScene()
            sc.add_triangles(o3c.Tensor(v.astype(np.float32)), o3c.Tensor(f))
            self._scenes[model.name] = sc
        return self._scenes[model.name]


class Stages(MetricContext):
    """Everything one pipeline process needs, built once: the metric context (library, model
    caches), segmenter, estimators and refiners (a stage that cannot be built is stored as its
    error string)."""

    def __init__(self, cfg: ProfileConfig) -> None:
        from ..objects.library import load_library

        super().__init__(cfg, load_library(cfg.objects))
        self.cell = None
        if cfg.cell:
            from ..cell import Cell

            self.cell = Cell.from_yaml(cfg.cell)
        seg_name = "gt" if cfg.masks == "gt" else "classical"
        self.segmenter = resolve_factory("segmenter", seg_name)(**cfg.segmenter_params)
        self.estimators: dict[str, Any] = {}
        for s in cfg.estimators:
            self.estimators[s.label] = self._build("estimator", s, {})
        self.refiners: dict[tuple[str, int | None], Any] = {}
        for c in cfg.combinations():
            key = (c.refiner, c.iterations)
            if key in self.refiners:
                continue
            s = cfg.spec("refiner", c.refiner)
            extra = {} if c.iterations is None else {iteration_param(s): c.iterations}
            self.refiners[key] = self._build("refiner", s, extra)
        # after the stages: torch-based factories set their own thread count (default 2)
        _set_threads(cfg.num_threads)

    def _build(self, kind: str, spec: StageSpec, extra: dict[str, Any]) -> Any:
        if kind == "estimator" and spec.name in ORACLES:
            return OracleEstimator(spec.name, **spec.params)
        try:
            factory = resolve_factory(kind, spec.name)
            params = {**spec.params, **extra}
            if getattr(factory, "accepts_device", False):
                params.setdefault("device", self.cfg.device)
            return factory(**params)
        except Exception as e:  # noqa: BLE001 - a combination that cannot run is skipped, not fatal
            return StageUnavailable(f"{kind} {spec.label!r}: {describe_error(e)}")

    def skipped(self) -> dict[str, str]:
        """Combination key -> reason, for combinations whose stages could not be built."""
        out = {}
        for c in self.cfg.combinations():
            e, r = self.estimators[c.estimator], self.refiners[(c.refiner, c.iterations)]
            bad = [x.reason for x in (e, r) if isinstance(x, StageUnavailable)]
            if bad:
                out[c.key] = "; ".join(bad)
        return out

@dataclass
class StageUnavailable:
    """Placeholder for a stage whose construction failed; ``reason`` says why."""

    reason: str


class OracleEstimator:
    """Ground-truth (optionally perturbed) hypotheses; needs the sample's GT, so the profiler
    calls ``hypotheses`` itself instead of ``estimate``.

    rot_deg: rotation error (degrees) about a uniformly random axis; trans_m: translation
    error (m) in a uniformly random direction; samples: hypotheses per GT instance.
    """

    needs_depth = False
    needs_rgb = False

    def __init__(self, name: str = "gt", rot_deg: float = 0.0, trans_m: float = 0.0, samples: int = 1) -> None:
        if rot_deg < 0 or trans_m < 0 or int(samples) < 1:
            raise ConfigError(f"gt-perturb: rot_deg, trans_m must be >= 0 and samples >= 1, got "
                              f"{rot_deg}, {trans_m}, {samples}")
        self.name, self.rot_deg, self.trans_m, self.samples = name, float(rot_deg), float(trans_m), int(samples)

    def hypotheses(self, gts: list, gt_to_inst: dict[int, int], library, rng: np.random.Generator
                   ) -> list[Hypothesis]:
        """``samples`` hypotheses for every GT instance matched to a segmented instance
        (``gt_to_inst``: GT index -> instance id)."""
        out = []
        for g in gts:
            if g.gt_index not in gt_to_inst:
                continue
            for _ in range(self.samples):
                T = perturb_pose(g.T_cam_obj, self.rot_deg, self.trans_m, rng)
                out.append(Hypothesis(library[g.obj_id].name, T, 1.0, gt_to_inst[g.gt_index], estimator=self.name))
        return out


def perturb_pose(T: np.ndarray, rot_deg: float, trans_m: float, rng: np.random.Generator) -> np.ndarray:
    """T (4x4 T_cam_obj) rotated by exactly ``rot_deg`` about a random axis through the object
    origin and shifted by exactly ``trans_m`` (m) in a random camera-frame direction."""
    from scipy.spatial.transform import Rotation

    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    out = np.array(T, dtype=np.float64, copy=True)
    out[:3, :3] = T[:3, :3] @ Rotation.from_rotvec(np.deg2rad(rot_deg) * axis).as_matrix()
    out[:3, 3] = T[:3, 3] + trans_m * d
    return out


# ----------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------
def pose_hash(T: np.ndarray) -> str:
    """12-hex hash of a 4x4 pose rounded to 1e-9 (m / rotation entries)."""
    a = np.round(np.asarray(T, dtype=np.float64), 9) + 0.0  # +0.0 folds -0.0 into 0.0
    return hashlib.sha1(a.tobytes()).hexdigest()[:12]


def stage_seed(seed: int, scene_id: int, im_id: int, label: str) -> int:
    h = hashlib.sha1(f"{seed}/{scene_id}/{im_id}/{label}".encode()).digest()
    return int.from_bytes(h[:4], "little") & 0x7FFFFFFF  # Open3D takes a signed 32-bit seed


def seed_everything(s: int) -> None:
    random.seed(s)
    np.random.seed(s)
    try:
        import open3d as o3d

        o3d.utility.random.seed(s)
    except (ImportError, AttributeError):
        pass
    import sys

    if "torch" in sys.modules:
        sys.modules["torch"].manual_seed(s)


def _set_threads(n: int) -> None:
    import sys

    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(max(1, int(n)))


def rss_mb() -> float:
    """Current resident set size of this process (MiB), from /proc (0 when unavailable)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return 0.0


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far (MiB; ru_maxrss is KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def select_frames(n_total: int, max_frames: int | None) -> list[int]:
    """Indices of an evenly spaced, deterministic subset (all when max_frames is None)."""
    if max_frames is None or max_frames >= n_total:
        return list(range(n_total))
    return sorted({int(round(x)) for x in np.linspace(0, n_total - 1, int(max_frames))})


def _pose_list(T: np.ndarray) -> list[float]:
    return [float(x) for x in np.asarray(T, dtype=np.float64).reshape(-1)]


def _fin(x: float) -> float | None:
    """JSON-safe float (None for inf/NaN)."""
    x = float(x)
    return x if np.isfinite(x) else None


def match_instances(instances: list[Instance], gts: list, masks: str) -> dict[int, int]:
    """GT index -> instance id. GT masks: identity. Segmented masks: greedy by mask IoU
    (>= MASK_MATCH_IOU) against the GT visible masks."""
    if masks == "gt":
        ids = {i.instance_id for i in instances}
        return {g.gt_index: g.gt_index for g in gts if g.gt_index in ids}
    pairs = []
    for g in gts:
        if g.mask_visib is None or not g.mask_visib.any():
            continue
        for inst in instances:
            inter = np.logical_and(g.mask_visib, inst.mask).sum()
            if inter == 0:
                continue
            iou = inter / np.logical_or(g.mask_visib, inst.mask).sum()
            if iou >= MASK_MATCH_IOU:
                pairs.append((float(iou), g.gt_index, inst.instance_id))
    out: dict[int, int] = {}
    used: set[int] = set()
    for iou, gi, ii in sorted(pairs, key=lambda p: (-p[0], p[1], p[2])):
        if gi not in out and ii not in used:
            out[gi] = ii
            used.add(ii)
    return out


# ----------------------------------------------------------------------------------------
# errors of one estimate
# ----------------------------------------------------------------------------------------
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
    pc = verts @ T[:3, :3].T + T[:3, 3]
    front = pc[:, 2] > 1e-6
    if not front.any():
        return (0, 0, 0, 0)
    if not front.all():
        return (0, 0, K.width, K.height)
    uu = K.fx * pc[:, 0] / pc[:, 2] + K.cx
    vv = K.fy * pc[:, 1] / pc[:, 2] + K.cy
    u0 = int(np.clip(np.floor(uu.min()) - 1, 0, K.width)); u1 = int(np.clip(np.ceil(uu.max()) + 2, 0, K.width))
    v0 = int(np.clip(np.floor(vv.min()) - 1, 0, K.height)); v1 = int(np.clip(np.ceil(vv.max()) + 2, 0, K.height))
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


INIT_ERROR_KEYS = ("add_s_m", "mssd_m", "re_deg", "te_m")


def pose_errors(ctx: MetricContext, model, T_e: np.ndarray, T_g: np.ndarray, frame: "Frame | MetricTask",
                gt_render: dict | None, bop: bool, keys: Iterable[str] | None = None) -> dict[str, Any]:
    """All per-instance errors of estimate T_e against ground truth T_g (both T_cam_obj).

    Keys: add_m, adds_m, add_s_m (ADD-S if the object is ADD-S-scored, else ADD), re_deg,
    te_m, re_sym_deg / te_sym_m (to the closest symmetric GT pose; = re/te without
    symmetries), proj_px, mssd_m, mspd_px, and with ``bop`` vsd (one error in [0, 1] per
    metrics.VSD_TAUS; the only error that renders). ``keys``: compute only these (e.g.
    INIT_ERROR_KEYS), default all.

    ``gt_render`` (a per-frame dict of this GT instance, shared across combinations) caches
    what depends only on the GT pose: its VSD render, the GT-posed symmetric model points and
    their projections (metrics.PreparedGT), and the errors of every estimate already scored
    (keyed by the exact pose bytes), so an estimate identical to an earlier one (the ``none``
    refiner, a refiner that returned its input, the initial pose) is scored once. Errors are
    deterministic functions of (T_e, T_g), so sharing changes no value."""
    from . import metrics as M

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
    pm = ctx.prepared(model)
    K = frame.intrinsics
    if gt_render is not None and "prep" in gt_render:
        gp = gt_render["prep"]
    else:
        gp = pm.gt(T_g[:3, :3], T_g[:3, 3], K)
        if gt_render is not None:
            gt_render["prep"] = gp
    Re, te, Rg, tg = T_e[:3, :3], T_e[:3, 3], T_g[:3, :3], T_g[:3, 3]
    r_deg, t_m = M.re_te(Re, te, Rg, tg)
    out: dict[str, Any] = {"re_deg": float(r_deg), "te_m": float(t_m)}
    if want is not None and not (want - set(INIT_ERROR_KEYS)):
        # initial-pose errors: only what the refinement study needs
        out["mssd_m"] = gp.mssd(Re, te)
        out["add_s_m"] = pm.adds(Re, te, Rg, tg) if model.adds_symmetric else pm.add(Re, te, Rg, tg)
        return {k: v for k, v in out.items() if k in want}
    # add, adds, mssd, and (symmetric objects: against the closest symmetric GT pose) proj, mspd
    out.update(gp.point_errors(Re, te, symmetric_proj=bool(model.adds_symmetric)))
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
    from . import metrics as M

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
                                test.astype(np.float64) * f, model.diameter, M.VSD_TAUS, M.VSD_DELTA_M)
    return [float(e) for e in errs]


# ----------------------------------------------------------------------------------------
# one frame
# ----------------------------------------------------------------------------------------
def _gt_instances(sample, library, min_px: int) -> tuple[list, list[Instance]]:
    """(GT instances of library objects, given Instances from their visible masks)."""
    gts = [g for g in sample.gt if g.obj_id in library]
    given = [Instance(g.mask_visib, [library[g.obj_id].name], source="gt", instance_id=g.gt_index)
             for g in gts if g.mask_visib is not None and int(g.mask_visib.sum()) >= min_px]
    return gts, given


def _check_modalities(est, frame: Frame, label: str) -> None:
    if getattr(est, "needs_depth", True) and frame.depth is None:
        raise StageError(f"estimator {label!r} needs depth but the frame has none")
    if getattr(est, "needs_rgb", False) and frame.rgb is None:
        raise StageError(f"estimator {label!r} needs RGB but the frame has none")


def _copy_hyps(hyps: list[Hypothesis]) -> list[Hypothesis]:
    out = []
    for h in hyps:
        c = copy.copy(h)
        c.T_cam_obj = np.array(h.T_cam_obj, dtype=np.float64, copy=True)
        c.notes, c.extras = list(h.notes), dict(h.extras)
        c.fit = copy.copy(h.fit)
        out.append(c)
    return out


@dataclass
class MetricJob:
    """The errors of one detected GT instance: estimate ``T_e`` and initial pose ``T_init``
    ((4, 4) T_cam_obj, m) against GT instance ``gt_index``. ``init_key`` = (estimator label,
    gt_index, hypothesis index) names the initial pose, scored once per frame."""

    gt_index: int
    T_e: np.ndarray
    T_init: np.ndarray
    init_key: tuple[str, int, int]


@dataclass
class MetricTask:
    """Everything the metrics of one frame need, sent as is to a metric worker: ``depth``
    (H, W) float32 m of the frame (None without VSD), its intrinsics, the GT instances
    gt_index -> (obj_id, (4, 4) T_cam_obj) and the jobs in record order."""

    depth: np.ndarray | None
    intrinsics: CameraIntrinsics
    gt: dict[int, tuple[int, np.ndarray]]
    jobs: list[MetricJob] = field(default_factory=list)


@dataclass
class PendingFrame:
    """A frame whose pipeline has run and whose metrics are still to compute: its records
    (result records, the frame record last), the instance records waiting for errors and, in
    the same order, ``task.jobs``."""

    records: list[dict]
    targets: list[dict]
    task: MetricTask


def score_task(ctx: MetricContext, task: MetricTask) -> tuple[list[dict], float]:
    """Errors of every job of ``task``, in order, and the time they took (ms). Each outcome
    has ``errors`` and ``init_errors`` (pose_errors dicts) or, when a metric raised a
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
            res["errors"] = pose_errors(ctx, model, j.T_e, T_g, task, cache, ctx.cfg.bop_metrics)
            if j.init_key not in init_cache:  # same initial pose for every refiner: once
                init_cache[j.init_key] = pose_errors(ctx, model, j.T_init, T_g, task, cache, False, INIT_ERROR_KEYS)
            res["init_errors"] = init_cache[j.init_key]
        except CellPoseError as e:
            res["failure"] = f"metrics: {describe_error(e)}"
        out.append(res)
    return out, (time.perf_counter() - t0) * 1e3


def finish_frame(pending: PendingFrame, outcomes: list[dict], metrics_ms: float, wait_ms: float = 0.0,
                 in_worker: bool = False) -> list[dict]:
    """The records of ``pending`` with the ``score_task`` outcomes filled in. The frame record
    gets the metric time ``metrics_ms``, the time this process waited for them ``wait_ms``,
    where they ran, and this call's own time (plus ``metrics_ms`` when computed in this
    process) added to its ``wall_ms``."""
    t0 = time.perf_counter()
    for rec, res in zip(pending.targets, outcomes, strict=True):
        failure = res.pop("failure", None)
        rec.update(res)
        if failure is not None:
            rec.update(detected=False, reason=failure)
    fr = pending.records[-1]
    fr.update(metrics_ms=metrics_ms, metrics_wait_ms=wait_ms, metrics_in_worker=in_worker,
              rss_mb=rss_mb(), peak_rss_mb=peak_rss_mb())
    fr["wall_ms"] += (time.perf_counter() - t0) * 1e3 + (0.0 if in_worker else metrics_ms)
    return pending.records


def profile_sample(stages: Stages, sample, frame_index: int, todo: Iterable[str] | None = None) -> list[dict]:
    """Run the combinations ``todo`` (keys; default all runnable) on one BopSample, metrics
    in this process.

    Returns a list of records: one "result" per combination and one "frame" record."""
    pending = pipeline_sample(stages, sample, frame_index, todo)
    return finish_frame(pending, *score_task(stages, pending.task))


def pipeline_sample(stages: Stages, sample, frame_index: int, todo: Iterable[str] | None = None) -> PendingFrame:
    """``profile_sample`` up to the metrics: segment, estimate, refine, and assign estimates to
    GT instances; the errors are left to ``score_task`` on the returned ``task``."""
    cfg = stages.cfg
    t_frame = time.perf_counter()
    skipped = stages.skipped()
    combos = [c for c in cfg.combinations() if c.key not in skipped]
    if todo is not None:
        want = set(todo)
        combos = [c for c in combos if c.key in want]
    lib = stages.library
    frame: Frame = sample.frame
    base = {"frame": int(frame_index), "scene_id": int(sample.scene_id), "im_id": int(sample.im_id)}
    gts, given = _gt_instances(sample, lib, cfg.min_mask_px)
    stage_ms_total = 0.0
    results: list[dict] = []
    task = MetricTask(frame.depth if cfg.bop_metrics else None, frame.intrinsics,
                      {int(g.gt_index): (int(g.obj_id), np.array(g.T_cam_obj, dtype=np.float64)) for g in gts})
    pending = PendingFrame(results, [], task)

    def fail_all(cs: list[Combination], where: str, e: BaseException | str, t: dict) -> None:
        reason = f"{where}: {e if isinstance(e, str) else describe_error(e)}"
        for c in cs:
            misses = [_miss(g, reason, lib[g.obj_id].diameter) for g in gts]
            results.append(_result(base, c, gts, t, error=reason, instances=misses))

    # -- segment (once per frame, shared by every combination) ----------------------------
    t_seg: dict[str, float] = {}
    seed_everything(stage_seed(cfg.seed, sample.scene_id, sample.im_id, "segment"))
    t0 = time.perf_counter()
    try:
        insts = stages.segmenter.segment(frame, lib, stages.cell, given=given)
        t_seg["segment"] = (time.perf_counter() - t0) * 1e3
    except Exception as e:  # noqa: BLE001
        t_seg["segment"] = (time.perf_counter() - t0) * 1e3
        fail_all(combos, "segment", e, t_seg)
        insts = None
    stage_ms_total += t_seg["segment"]
    gt_to_inst = match_instances(insts or [], gts, cfg.masks) if insts is not None else {}
    for est_label in ([] if insts is None else list(dict.fromkeys(c.estimator for c in combos))):
        est = stages.estimators[est_label]
        est_combos = [c for c in combos if c.estimator == est_label]
        t_est = dict(t_seg)
        seed = stage_seed(cfg.seed, sample.scene_id, sample.im_id, f"estimate/{est_label}")
        seed_everything(seed)
        t0 = time.perf_counter()
        try:
            _check_modalities(est, frame, est_label)
            if isinstance(est, OracleEstimator):
                hyps = est.hypotheses(gts, gt_to_inst, lib, np.random.default_rng(seed))
            else:
                hyps = list(est.estimate(frame, insts, lib)) if insts else []
            t_est["estimate"] = (time.perf_counter() - t0) * 1e3
        except Exception as e:  # noqa: BLE001
            t_est["estimate"] = (time.perf_counter() - t0) * 1e3
            stage_ms_total += t_est["estimate"]
            fail_all(est_combos, "estimate", e, t_est)
            continue
        stage_ms_total += t_est["estimate"]
        init_hashes = [pose_hash(h.T_cam_obj) for h in hyps]
        hyps_pristine = _copy_hyps(hyps)
        for c in est_combos:
            ref = stages.refiners[(c.refiner, c.iterations)]
            t = dict(t_est)
            seed_everything(stage_seed(cfg.seed, sample.scene_id, sample.im_id, f"refine/{c.refiner}"))
            h_in = _copy_hyps(hyps)
            t0 = time.perf_counter()
            try:
                refined = list(ref.refine(frame, insts, h_in, lib)) if h_in else []
                t["refine"] = (time.perf_counter() - t0) * 1e3
            except Exception as e:  # noqa: BLE001
                t["refine"] = (time.perf_counter() - t0) * 1e3
                stage_ms_total += t["refine"]
                fail_all([c], "refine", e, t)
                continue
            stage_ms_total += t["refine"]
            if [pose_hash(h.T_cam_obj) for h in hyps] != init_hashes:
                # The refiner mutated the shared hypotheses: later refiners would not be paired.
                hyps = _copy_hyps(hyps_pristine)
                fail_all([c], "refine", "StageError: refiner modified its input hypotheses in place "
                         "(pairing broken)", t)
                continue
            if len(refined) != len(hyps):
                fail_all([c], "refine", f"StageError: refiner returned {len(refined)} hypotheses for {len(hyps)}", t)
                continue
            results.append(_assign(lib, cfg, base, c, gts, gt_to_inst, hyps, refined, init_hashes, t,
                                   isinstance(est, OracleEstimator), pending))
    # rss / metric fields: set by finish_frame
    results.append({"type": "frame", **base, "wall_ms": (time.perf_counter() - t_frame) * 1e3,
                    "stage_ms": stage_ms_total, "metrics_ms": 0.0, "metrics_wait_ms": 0.0,
                    "metrics_in_worker": False, "combos": [c.key for c in combos],
                    "rss_mb": 0.0, "peak_rss_mb": 0.0, "pid": os.getpid()})
    return pending


def _result(base: dict, c: Combination, gts: list, t: dict, error: str | None = None,
            instances: list[dict] | None = None, extra: list[dict] | None = None) -> dict:
    rec = {"type": "result", **base, "combo": c.key, "estimator": c.estimator, "refiner": c.refiner,
           "iterations": c.iterations, "error": error,
           "stage_ms": {k: float(v) for k, v in t.items()},
           "n_gt": len(gts), "rss_mb": rss_mb()}
    rec["instances"] = instances or []
    rec["extra"] = extra or []
    return rec


def _miss(g, reason: str, diameter: float | None = None) -> dict:
    return {"gt_index": int(g.gt_index), "obj_id": int(g.obj_id), "visib_fract": _fin(g.visib_fract),
            "sample": 0, "detected": False, "reason": reason,
            "diameter_m": None if diameter is None else float(diameter)}


def _assign(lib: "ObjectLibrary", cfg: ProfileConfig, base: dict, c: Combination, gts: list,
            gt_to_inst: dict[int, int], hyps: list[Hypothesis], refined: list[Hypothesis], init_hashes: list[str],
            t: dict, keep_all_samples: bool, pending: PendingFrame) -> dict:
    """Assign refined hypotheses to GT instances: the result record of combination ``c``; the
    errors of its detected instances are queued on ``pending`` (copies of the poses)."""
    n_h = max(1, len(refined))
    per_obj_est = t.get("estimate", 0.0) / max(1, len({h.instance_id for h in hyps}))
    used: set[int] = set()
    instances = []
    for g in gts:
        iid = gt_to_inst.get(g.gt_index)
        name = lib[g.obj_id].name
        on_inst = [k for k, h in enumerate(refined) if iid is not None and h.instance_id == iid]
        if iid is None:
            why = "not segmented" if cfg.masks == "auto" else "mask missing or dropped by the segmenter"
            instances.append(_miss(g, why, lib[g.obj_id].diameter))
            continue
        if not on_inst:
            notes = [n for h in hyps if h.instance_id == iid for n in h.notes]
            instances.append(_miss(g, "no hypothesis" + (f" ({notes[0]})" if notes else ""), lib[g.obj_id].diameter))
            continue
        if keep_all_samples:
            cand = [k for k in on_inst if refined[k].obj_id == name]
        else:
            # What a pipeline would report for the instance: its highest-score hypothesis, over
            # all candidate objects when the segmenter did not know the class.
            best = max(on_inst, key=lambda k: (refined[k].score, -k))
            if refined[best].obj_id != name:
                instances.append(_miss(g, f"wrong object ({refined[best].obj_id} chosen)", lib[g.obj_id].diameter))
                continue
            cand = [best]
        model = lib[g.obj_id]
        for s, k in enumerate(cand):
            used.add(k)
            h, h0 = refined[k], hyps[k]
            rec = {"gt_index": int(g.gt_index), "obj_id": int(g.obj_id), "visib_fract": _fin(g.visib_fract),
                   "sample": s, "detected": True, "reason": None, "init_hash": init_hashes[k],
                   "T_init": _pose_list(h0.T_cam_obj), "T_est": _pose_list(h.T_cam_obj),
                   "score": float(h.score), "diameter_m": float(model.diameter),
                   "symmetric": bool(model.adds_symmetric),
                   "estimate_ms": per_obj_est,
                   "refine_ms": float(h.fit.time_ms) if h.fit is not None else t.get("refine", 0.0) / n_h,
                   "fit": None if h.fit is None else {"fitness": float(h.fit.fitness),
                                                     "rmse_m": _fin(h.fit.inlier_rmse),
                                                     "iterations": int(h.fit.iterations)},
                   "notes": list(h.notes)}
            pending.targets.append(rec)
            pending.task.jobs.append(MetricJob(int(g.gt_index), np.array(h.T_cam_obj, dtype=np.float64),
                                               np.array(h0.T_cam_obj, dtype=np.float64),
                                               (c.estimator, int(g.gt_index), k)))
            instances.append(rec)
    # Estimates not matched to a GT instance (wrong object, or an instance that is no GT
    # part): the best hypothesis of each such instance, for the BOP CSV.
    best_of: dict[int, int] = {}
    for k, h in enumerate(refined):
        b = best_of.get(h.instance_id)
        if b is None or h.score > refined[b].score:
            best_of[h.instance_id] = k
    matched_insts = {refined[k].instance_id for k in used}
    extra = [{"obj_id": int(lib[refined[k].obj_id].obj_id), "score": float(refined[k].score),
              "T_est": _pose_list(refined[k].T_cam_obj)}
             for iid, k in sorted(best_of.items()) if iid not in matched_insts and refined[k].obj_id in lib]
    return _result(base, c, gts, t, instances=instances, extra=extra)


# ----------------------------------------------------------------------------------------
# cache (resume)
# ----------------------------------------------------------------------------------------
class ResultCache:
    """Append-only JSONL of records in ``out_dir/cache.jsonl``; line 1 is a header with the
    config fingerprint and the stages seen so far. A truncated line (interrupted write) is
    ignored. Resuming with other shared settings, or with a stage label whose name/params
    changed, raises ConfigError (the cached entries would not be comparable)."""

    def __init__(self, out_dir: str | Path, cfg: ProfileConfig, resume: bool) -> None:
        self.path = Path(out_dir) / "cache.jsonl"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fingerprint = cfg.fingerprint()
        self.stages = cfg.stage_fingerprints()
        self.records: list[dict] = []
        lines: list[str] = []
        if resume and self.path.is_file():
            lines = self._load()
        header = {"type": "header", "version": CACHE_VERSION, "fingerprint": self.fingerprint,
                  "stages": self.stages, "config": cfg.to_dict()}
        # Rewritten whole: merged header, and no torn tail so new lines start on a fresh line.
        self.path.write_text(json.dumps(header, default=str) + "\n" + "".join(g + "\n" for g in lines))

    def _load(self) -> list[str]:
        lines = self.path.read_text().splitlines()
        good = []
        for n, line in enumerate(lines):
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # interrupted write
            if n == 0:
                if rec.get("type") != "header" or rec.get("version") != CACHE_VERSION:
                    raise ConfigError(f"{self.path}: not a cellpose6d profile cache (version {CACHE_VERSION})")
                if rec.get("fingerprint") != self.fingerprint:
                    raise ConfigError(
                        f"{self.path}: made with a different configuration (dataset, objects, masks, seed, BOP "
                        "metrics or segmenter changed); use another --out or run without --resume")
                old = rec.get("stages", {})
                changed = [k for k in old if k in self.stages and old[k] != self.stages[k]]
                if changed:
                    raise ConfigError(f"{self.path}: stages {changed} have other names/parameters than in the "
                                      "cached run; give the variant a new label or run without --resume")
                self.stages = {**old, **self.stages}
                continue
            good.append(line)
            self.records.append(rec)
        return good

    def done(self) -> set[tuple[int, str]]:
        """(frame index, combination key) pairs already computed."""
        return {(r["frame"], r["combo"]) for r in self.records if r.get("type") == "result"}

    def append(self, recs: list[dict]) -> None:
        lines = [json.dumps(r, default=_json_default) for r in recs]
        with self.path.open("a") as fh:
            fh.write("".join(line + "\n" for line in lines))
            fh.flush()
            os.fsync(fh.fileno())
        self.records.extend(json.loads(line) for line in lines)  # as a resumed run reads them


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


# ----------------------------------------------------------------------------------------
# the run
# ----------------------------------------------------------------------------------------
@dataclass
class ProfileRun:
    """What ``run_profile`` returns: the records of the selected frames and combinations,
    skipped combinations (key -> reason), the selected frame indices, wall time (s), the
    report summary (None when ``write_report=False``), and the number of metric worker
    processes this run used (0 = metrics in the pipeline's process)."""

    config: ProfileConfig
    records: list[dict]
    skipped: dict[str, str]
    frames: list[int]
    wall_s: float
    summary: dict | None = None
    out_dir: Path | None = None
    engine: str = "serial"
    metric_workers: int = 0


def plan(cfg: ProfileConfig, done: set[tuple[int, str]], n_total: int,
         skipped: dict[str, str]) -> tuple[list[int], dict[int, list[str]]]:
    """(selected frames, frame -> combination keys still to compute)."""
    frames = select_frames(n_total, cfg.max_frames)
    keys = [c.key for c in cfg.combinations() if c.key not in skipped]
    todo = {}
    for f in frames:
        missing = [k for k in keys if (f, k) not in done]
        if missing:
            todo[f] = missing
    return frames, todo


def run_profile(cfg: ProfileConfig, out_dir: str | Path, engine: str = "serial", address: str | None = None,
                resume: bool = False, write_report: bool = True, progress: bool = True,
                study: str | None = None, workers: int | None = None, plots: bool = True) -> ProfileRun:
    """Profile every combination of ``cfg`` on the dataset; results go to ``out_dir``.

    engine: "serial" (this process) or "ray" (frames spread over a Ray cluster: ``address``
    of an existing cluster, else a local one with ``workers`` CPUs). ``resume`` reuses
    ``out_dir/cache.jsonl`` and computes only missing (frame, combination) entries.
    ``write_report`` / ``plots``: write the report files / its PNGs (plots cost a few seconds).
    ``cfg.metric_workers``: serial engine only (see ``engines.SerialEngine``).
    Raises DatasetError when the dataset is not BOP; failing combinations are reported, not raised.
    """
    from ..data.bop import BopDataset
    from .engines import get_engine

    t_run = time.perf_counter()
    out_dir = Path(out_dir)
    n_total = len(BopDataset(cfg.dataset))  # fails fast on a folder that is not BOP
    with get_engine(engine, address=address, workers=workers) as eng:
        cache = ResultCache(out_dir, cfg, resume)
        skipped = eng.open(cfg)
        frames, todo = plan(cfg, cache.done(), n_total, skipped)
        eng.run(todo, cache.append, progress=progress)
        metric_workers = eng.metric_workers
    keys = {c.key for c in cfg.combinations()}
    fset = set(frames)
    latest: dict[tuple, dict] = {}
    for n, r in enumerate(cache.records):
        if r.get("frame") not in fset:
            continue
        if r["type"] == "result" and r.get("combo") in keys:
            latest[("result", r["frame"], r["combo"])] = r  # last one wins
        elif r["type"] == "frame":  # all kept: each is work done (a resumed frame has two)
            latest[("frame", r["frame"], str(n))] = r
    records = sorted(latest.values(), key=lambda r: (r["frame"], r["type"] != "result", r.get("combo") or ""))
    run = ProfileRun(cfg, records, skipped, frames, time.perf_counter() - t_run, out_dir=out_dir, engine=engine,
                     metric_workers=metric_workers)
    if write_report:
        from .report import write_report as _write

        run.summary = _write(run, out_dir, study=study, plots=plots)
    return run


def format_exception(e: BaseException) -> str:  # pragma: no cover - debugging aid
    return "".join(traceback.format_exception(type(e), e, e.__traceback__))

"""What to profile: stage specs, combinations and ``ProfileConfig``, and how a stage name
becomes a factory.

Stage names: registry names (``cellpose6d.registry``), a ``"module:attr"`` factory path, or
the oracle estimators ``gt`` (ground-truth poses; "ICP from GT" = what the sensor noise
allows) and ``gt-perturb`` (GT rotated by ``rot_deg`` about a random axis and shifted by
``trans_m`` in a random direction, ``samples`` hypotheses per instance; the refinement-basin
study uses it), built by ``stages.OracleEstimator``.
"""
from __future__ import annotations

import dataclasses
import hashlib
import inspect
import json
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable

from ...errors import ConfigError

if TYPE_CHECKING:
    from ...config import PipelineConfig

ORACLES = ("gt", "gt-perturb")
# Keyword names under which refiners take their iteration budget (ICP max_iterations, learned M).
ITERATION_PARAMS = ("max_iterations", "max_iteration", "iterations", "n_iterations", "num_iterations", "M")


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
        masks: "gt" (given ground-truth visible masks) or "auto" (the pipeline's own segmenter).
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
        cell: optional cell YAML (bin/table geometry for the classical segmenter; with it the
            collision / grasp stage runs too, as in ``cellpose6d predict``).
        pipeline: pipeline config YAML of everything around the profiled estimator and refiner
            (verification, fallback, candidates; None = ``PipelineConfig.product_default()``,
            what ``cellpose6d predict`` runs).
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
    pipeline: str | None = None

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

    def pipeline_config(self) -> "PipelineConfig":
        """The PipelineConfig the profiled combinations run in, built as ``cellpose6d predict``
        builds it from the same flags: ``pipeline`` (or the product default) with the
        segmenter of ``masks``, the device and threads; collision and grasps only with a cell.
        Its estimator / refiner are placeholders: each combination brings its own."""
        from ...config import PipelineConfig, StageConfig

        pc = PipelineConfig.from_yaml(self.pipeline) if self.pipeline else PipelineConfig.product_default()
        if self.masks == "gt":
            seg = StageConfig("gt", dict(self.segmenter_params))
        else:  # the pipeline's own segmentation, as predict --masks auto
            name = "auto" if pc.segmenter.name in ("gt", "given") else pc.segmenter.name
            seg = StageConfig(name, dict(self.segmenter_params) or dict(pc.segmenter.params))
        pc = pc.replace(segmenter=seg, estimator="fpfh", refiner="none")
        pc.device, pc.num_threads = self.device, int(self.num_threads)
        if self.cell is None:
            pc.collision.enabled = False
            pc.grasps.enabled = False
        return pc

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


def resolve_factory(kind: str, name: str) -> Callable[..., Any]:
    """Registry name or ``"module:attr"`` -> factory (imports the module)."""
    if ":" in name:
        import importlib

        mod, attr = name.split(":", 1)
        obj: Any = importlib.import_module(mod)
        for part in attr.split("."):
            obj = getattr(obj, part)
        return obj
    from ... import registry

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

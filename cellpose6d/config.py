"""PipelineConfig: which stage runs under which name, with which parameters. YAML in/out.

Example YAML::

    segmenter: {name: classical}
    estimator: {name: fpfh, params: {voxel_frac: 0.05}}
    refiner: {name: icp-p2l, params: {max_iterations: 30}}
    verify: {enabled: true, min_score: 0.6}
    collision: {enabled: true, penetration_tol: 0.005}
    grasps: {enabled: true, max_grasps: 5}
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from .errors import ConfigError

# Shipped network weights + manifests (written by ``cellpose6d train ... --install``).
WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "objects" / "weights"


@dataclass
class StageConfig:
    """A registered stage name (see ``cellpose6d.registry``) and its keyword parameters."""

    name: str
    params: dict[str, Any] = field(default_factory=dict)


@dataclass
class VerifyConfig:
    enabled: bool = True
    # Below this verification score a part is reported but never grasp-ready (0.6: measured, a
    # 1 cm / 5 deg error scores ~0.27 and a 3 mm / 3 deg error ~0.83 on synthetic scenes).
    min_score: float = 0.6
    params: dict[str, Any] = field(default_factory=dict)


@dataclass
class CollisionConfig:
    enabled: bool = True
    # A pose penetrating the static cell geometry or other parts deeper than this (m) is implausible.
    penetration_tol: float = 0.005
    params: dict[str, Any] = field(default_factory=dict)


@dataclass
class GraspConfig:
    enabled: bool = True
    max_grasps: int = 5
    params: dict[str, Any] = field(default_factory=dict)


@dataclass
class PipelineConfig:
    """All stage choices. Defaults: the classical pipeline (classical segmenter, FPFH + RANSAC,
    point-to-plane ICP); ``PipelineConfig.learned()`` gives the learned default once weights exist."""

    segmenter: StageConfig = field(default_factory=lambda: StageConfig("classical"))
    estimator: StageConfig = field(default_factory=lambda: StageConfig("fpfh"))
    refiner: StageConfig = field(default_factory=lambda: StageConfig("icp-p2l"))
    # Estimator used for an instance the main estimator cannot handle (None = report low score).
    fallback_estimator: StageConfig | None = None
    # Also re-estimate with the fallback (then refine and verify; the better verified pose is
    # kept) an instance whose refined pose makes the camera see through the model on more than
    # this fraction of its pixels (VerifyScores.free_space_violation). None = only on failure.
    # A true pose stays under 0.02 on 90 % of generated instances; every wrong pose of the
    # learned estimator + multiscale ICP measured was above 0.23 (README, hybrid figures).
    fallback_max_violation: float | None = None
    verify: VerifyConfig = field(default_factory=VerifyConfig)
    collision: CollisionConfig = field(default_factory=CollisionConfig)
    grasps: GraspConfig = field(default_factory=GraspConfig)
    # When the segmenter does not know the class, the estimator returns one hypothesis per
    # library object; with max_candidates > 0 only the best few (by estimator score) are refined
    # and verified. Off by default: on the demo scene the network's confidence ranked the right
    # class outside its top 3 for 3 of 6 parts (5/6 correct unpruned, 2/6 with k = 3).
    max_candidates: int = 0
    num_threads: int = 2
    device: str = "cpu"

    @classmethod
    def product_default(cls) -> "PipelineConfig":
        """The default a cell gets: the shipped learned estimator (when its weights are in
        ``objects/weights/``) refined by coarse-to-fine Open3D ICP, with FPFH + RANSAC as the
        second opinion for parts whose refined pose sees through the model on > 30 % of its
        pixels; else the classical FPFH + ICP pipeline. Measured on 100 held-out generated
        frames (README, whole-pipeline figures): 98.5 % ADD(-S)@0.1d with 15 % of the parts
        re-estimated, 97.9 % without the fallback, FPFH + ICP 96.0 % at 2.9x the time. The
        learned refiner (registry ``learned``, ``chain``) is not in the default: one
        iteration before the ICP gives 97.7 %."""
        est = "pixelfusion-rgbd"
        if (WEIGHTS_DIR / f"{est}.pt").is_file():
            return cls(estimator=StageConfig(est), refiner=StageConfig("icp-multiscale"),
                       fallback_estimator=StageConfig("fpfh"), fallback_max_violation=0.3)
        return cls()

    @classmethod
    def from_dict(cls, d: Any, where: str = "config") -> "PipelineConfig":
        if d is None:
            return cls()
        if not isinstance(d, dict):
            raise ConfigError(f"{where}: expected a mapping, got {type(d).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"{where}: unknown keys {sorted(unknown)}; expected some of {sorted(known)}")
        kw: dict[str, Any] = {}
        for key in ("segmenter", "estimator", "refiner", "fallback_estimator"):
            if key in d:
                kw[key] = None if d[key] is None else _stage(d[key], f"{where}.{key}")
        for key, typ in (("verify", VerifyConfig), ("collision", CollisionConfig), ("grasps", GraspConfig)):
            if key in d:
                kw[key] = _sub(typ, d[key], f"{where}.{key}")
        if "max_candidates" in d:
            kw["max_candidates"] = int(d["max_candidates"])
        if d.get("fallback_max_violation") is not None:
            kw["fallback_max_violation"] = float(d["fallback_max_violation"])
        if "num_threads" in d:
            kw["num_threads"] = int(d["num_threads"])
        if "device" in d:
            kw["device"] = str(d["device"])
        return cls(**kw)

    @classmethod
    def from_yaml(cls, path: str | Path) -> "PipelineConfig":
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"config file {path} does not exist")
        try:
            return cls.from_dict(yaml.safe_load(path.read_text()), where=str(path))
        except yaml.YAMLError as e:
            raise ConfigError(f"config file {path} is not valid YAML: {e}") from e

    def __post_init__(self) -> None:
        v = self.fallback_max_violation
        if v is not None and not 0.0 <= v < 1.0:
            raise ConfigError(f"fallback_max_violation must be in [0, 1) (a fraction of pixels) or None, got {v}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_yaml(self, path: str | Path) -> None:
        Path(path).write_text(yaml.safe_dump(self.to_dict(), sort_keys=False))

    def replace(self, **stages: str | StageConfig | None) -> "PipelineConfig":
        """Copy with some stages swapped by name, e.g. ``cfg.replace(refiner="kiss")``."""
        kw = {}
        for k, v in stages.items():
            kw[k] = StageConfig(v) if isinstance(v, str) else v
        return dataclasses.replace(self, **kw)


def _stage(v: Any, where: str) -> StageConfig:
    if isinstance(v, str):
        return StageConfig(v)
    if not isinstance(v, dict) or "name" not in v:
        raise ConfigError(f"{where}: expected a stage name or {{name: ..., params: {{...}}}}, got {v!r}")
    params = v.get("params") or {}
    if not isinstance(params, dict):
        raise ConfigError(f"{where}.params: expected a mapping, got {type(params).__name__}")
    extra = set(v) - {"name", "params"}
    if extra:
        raise ConfigError(f"{where}: unknown keys {sorted(extra)}; expected 'name' and 'params'")
    return StageConfig(str(v["name"]), dict(params))


def _sub(typ: type, v: Any, where: str) -> Any:
    if not isinstance(v, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(v).__name__}")
    known = {f.name for f in dataclasses.fields(typ)}
    unknown = set(v) - known
    if unknown:
        raise ConfigError(f"{where}: unknown keys {sorted(unknown)}; expected some of {sorted(known)}")
    return typ(**v)

"""The stages one profiling process runs, built once: the product's ``Pipeline`` (segmenter,
verifier, fallback, grasp filter from ``ProfileConfig.pipeline_config``) and every profiled
estimator and refiner, run through ``Pipeline.with_stages``; the oracle estimators; seeding.

Determinism: before every stage call the numpy / random / Open3D / torch seeds are set from
``(seed, scene_id, im_id, stage label)`` (``stage_seed``), so results do not depend on frame
order, on which combinations are run, on resuming or on the engine (serial or Ray).
"""
from __future__ import annotations

import hashlib
import random
import sys
from dataclasses import dataclass
from typing import Any

import numpy as np

from ... import registry
from ...errors import ConfigError
from ...geometry.rotations import perturb_pose
from ...types import Hypothesis
from ..scoring import MetricContext, describe_error
from .spec import ORACLES, ProfileConfig, StageSpec, iteration_param, resolve_factory


class Stages(MetricContext):
    """Everything one pipeline process needs, built once: the metric context (library, model
    caches), the product ``pipeline`` whose estimator and refiner each combination replaces
    (``pipeline_for``), and the estimators and refiners (a stage that cannot be built is
    stored as a ``StageUnavailable``)."""

    def __init__(self, cfg: ProfileConfig) -> None:
        from ...objects.library import load_library
        from ...pipeline import Pipeline

        super().__init__(cfg, load_library(cfg.objects))
        self.cell = None
        if cfg.cell:
            from ...cell import Cell

            self.cell = Cell.from_yaml(cfg.cell)
        self.pipeline = Pipeline(self.library, self.cell, cfg.pipeline_config())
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
        set_threads(cfg.num_threads)

    def pipeline_for(self, estimator_label: str, refiner_key: tuple[str, int | None] | None = None):
        """The product pipeline with this combination's estimator (kept for an oracle, which the
        profiler calls itself) and refiner."""
        est = self.estimators[estimator_label]
        return self.pipeline.with_stages(estimator=None if isinstance(est, OracleEstimator) else est,
                                         refiner=None if refiner_key is None else self.refiners[refiner_key])

    def _build(self, kind: str, spec: StageSpec, extra: dict[str, Any]) -> Any:
        if kind == "estimator" and spec.name in ORACLES:
            return OracleEstimator(spec.name, **spec.params)
        try:
            factory = resolve_factory(kind, spec.name)
            params = {**spec.params, **extra}
            if getattr(registry.stage_class(factory), "uses_device", False):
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

    rot_deg: rotation error (degrees) about a uniformly random axis through the object origin,
    in the object frame; trans_m: translation error (m) in a uniformly random camera-frame
    direction (``geometry.rotations.perturb_pose``); samples: hypotheses per GT instance.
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
                T = perturb_pose(g.T_cam_obj, np.deg2rad(self.rot_deg), self.trans_m, rng, frame="object")
                out.append(Hypothesis(library[g.obj_id].name, T, 1.0, gt_to_inst[g.gt_index], estimator=self.name))
        return out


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
    if "torch" in sys.modules:
        sys.modules["torch"].manual_seed(s)



def set_threads(n: int) -> None:
    """torch threads of this process (when torch is loaded)."""
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(max(1, int(n)))


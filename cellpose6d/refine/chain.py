"""Refiners in sequence, e.g. the learned refiner's coarse correction followed by ICP's
precise fit: ``{name: chain, params: {stages: [learned, icp-p2l]}}``."""
from __future__ import annotations

from typing import Any

from ..errors import ConfigError
from ..objects.model import ObjectLibrary
from ..types import Frame, Hypothesis, Instance
from .base import Refiner


class ChainRefiner(Refiner):
    """Runs ``stages`` (registry names, or ``{name:, params:}`` mappings) one after another on
    the same hypotheses. The reported fit is the last stage's, with iterations and time summed."""

    name = "chain"
    uses_device = True

    def __init__(self, stages: list[Any] | None = None, device: str | None = None) -> None:
        from .. import registry

        stages = stages or ["learned", "icp-p2l"]
        self.stages = []
        for s in stages:
            if isinstance(s, str):
                s = {"name": s}
            if not isinstance(s, dict) or "name" not in s or s["name"] == "chain":
                raise ConfigError(f"chain refiner: each stage must be a refiner name or {{name, params}}, got {s!r}")
            self.stages.append(registry.create("refiner", s["name"], default_device=device,
                                               **dict(s.get("params") or {})))
        self.name = "+".join(st.name for st in self.stages)

    def refine(self, frame: Frame, instances: list[Instance], hypotheses: list[Hypothesis],
               library: ObjectLibrary) -> list[Hypothesis]:
        total_ms: dict[int, float] = {}
        total_it: dict[int, int] = {}
        for st in self.stages:
            hypotheses = st.refine(frame, instances, hypotheses, library)
            for k, h in enumerate(hypotheses):
                if h.fit is not None:
                    total_ms[k] = total_ms.get(k, 0.0) + h.fit.time_ms
                    total_it[k] = total_it.get(k, 0) + h.fit.iterations
        for k, h in enumerate(hypotheses):
            if h.fit is not None:
                h.fit.time_ms, h.fit.iterations, h.fit.refiner = total_ms.get(k, 0.0), total_it.get(k, 0), self.name
        return hypotheses

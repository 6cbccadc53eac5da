"""Initial-pose estimator interface: (Frame, [Instance]) -> [Hypothesis].

Two shapes of estimator fit one signature:
- crop-based (FPFH, seed 001 pixel fusion, seed 002 C/G-AF, seed 003 GFA-Net): one or a
  few hypotheses per instance, computed from the instance's crop; batch over instances
  inside ``estimate`` for speed.
- scene-level (seed 000 DMG6D): runs once on the whole frame and assigns its per-object
  predictions to instances by mask overlap (or returns new instances' ids via
  ``Hypothesis.instance_id``).

An estimator that cannot handle an instance (too few points, unknown object) returns a
hypothesis with score 0 and a note saying why, instead of dropping it silently.
"""
from __future__ import annotations

from abc import ABC, abstractmethod

from ..objects.model import ObjectLibrary
from ..types import Frame, Hypothesis, Instance


class Estimator(ABC):
    name: str = "estimator"
    needs_depth: bool = True
    needs_rgb: bool = False

    @abstractmethod
    def estimate(self, frame: Frame, instances: list[Instance], library: ObjectLibrary) -> list[Hypothesis]:
        """Hypotheses for the instances (``Hypothesis.instance_id`` = ``Instance.instance_id``).
        An instance with several candidate ``obj_ids`` gets one hypothesis per candidate."""

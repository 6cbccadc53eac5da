"""Initial-pose estimator interface: (Frame, [Instance]) -> [Hypothesis].

An estimator computes one or a few hypotheses per instance from the instance's crop and
batches over instances inside ``estimate`` for speed (FPFH + RANSAC; the learned crop
estimators of :mod:`cellpose6d.estimate.crops`: the pixel-wise fusion network, C/G-AF,
DMG6D, GFA-Net).

An estimator that cannot handle an instance (too few points, unknown object) returns a
hypothesis with score 0 and a note saying why, instead of dropping it silently.

Capabilities (class attributes, read by the Pipeline and the registry): ``needs_depth`` /
``needs_rgb`` (a frame without them is a StageError before the stage runs), ``uses_device``
(takes a ``device`` parameter: the Pipeline passes its configured device), ``trainable``
(``cellpose6d train`` can train it).
"""
from __future__ import annotations

from abc import ABC, abstractmethod

from ..objects.model import ObjectLibrary
from ..types import Frame, Hypothesis, Instance


class Estimator(ABC):
    name: str = "estimator"
    needs_depth: bool = True
    needs_rgb: bool = False
    uses_device: bool = False
    trainable: bool = False

    @abstractmethod
    def estimate(self, frame: Frame, instances: list[Instance], library: ObjectLibrary) -> list[Hypothesis]:
        """Hypotheses for the instances (``Hypothesis.instance_id`` = ``Instance.instance_id``).
        An instance with several candidate ``obj_ids`` gets one hypothesis per candidate."""

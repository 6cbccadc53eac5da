"""Refiner interface: (Frame, [Instance], [Hypothesis]) -> [Hypothesis] with ``fit`` set.

:class:`Refiner` is the stage contract (``refine``). Point-based refiners (Open3D ICP,
KISS-ICP) derive from :class:`PointRefiner` and implement ``refine_points``: the observed
camera-frame points of the instance against the object model. Learned refiners that need
the image crop implement ``refine`` themselves (batched over a frame's hypotheses).

Capabilities (class attributes): ``uses_device`` (takes a ``device`` parameter: the
Pipeline passes its configured device), ``trainable`` (``cellpose6d train`` trains it).
"""
from __future__ import annotations

import copy
import time
from abc import ABC, abstractmethod

import numpy as np

from ..geometry.clouds import map_pinned, open3d_threads
from ..geometry.transforms import smoothed_instance_points
from ..objects.model import ObjectLibrary, ObjectModel
from ..types import Frame, Hypothesis, Instance, RefineFit


class Refiner(ABC):
    name: str = "refiner"
    uses_device: bool = False
    trainable: bool = False

    @abstractmethod
    def refine(self, frame: Frame, instances: list[Instance], hypotheses: list[Hypothesis],
               library: ObjectLibrary) -> list[Hypothesis]:
        """Refined copies of ``hypotheses`` (same order, ``fit`` set); a hypothesis the refiner
        cannot handle is returned unchanged with a note."""


class PointRefiner(Refiner):
    """A refiner of the observed points of each hypothesis' instance (``refine_points``)."""

    # Fewer observed points than this and the refiner leaves the pose as it is (with a note).
    min_points: int = 20
    # Threads refining a frame's hypotheses at once (:func:`~cellpose6d.geometry.clouds.map_pinned`);
    # only for refiners whose ``refine_points`` is safe to run so (Open3D ICP sets it).
    workers: int = 1
    # The observed depth is averaged over the instance's pixels in a (2 r + 1)^2 window before
    # back-projection (``geometry.transforms.smoothed_instance_points``); 0 = as measured.
    smooth_px: int = 0
    # ... only for instances whose estimated per-pixel depth noise is at least this (m).
    smooth_min_noise_m: float = 0.0

    def refine(self, frame: Frame, instances: list[Instance], hypotheses: list[Hypothesis],
               library: ObjectLibrary) -> list[Hypothesis]:
        by_id = {inst.instance_id: inst for inst in instances}
        # An instance of unknown class has one hypothesis per candidate object: back-project
        # once per instance, in the workers (beside the other parts' ICP, not before it). Two
        # workers racing on one instance compute the same points; the first stored is kept.
        observed: dict[int, np.ndarray] = {}

        def points_of(iid: int) -> np.ndarray:
            pts = observed.get(iid)
            if pts is None:
                inst = by_id.get(iid)
                pts = (smoothed_instance_points(frame.depth, frame.intrinsics, inst.mask, self.smooth_px,
                                                self.smooth_min_noise_m)
                       if (inst is not None and frame.depth is not None) else np.zeros((0, 3)))
                pts = observed.setdefault(iid, pts)
            return pts

        def one(h: Hypothesis) -> Hypothesis:
            h = copy.copy(h)
            h.notes = list(h.notes)
            pts = points_of(h.instance_id)
            t0 = time.perf_counter()
            if len(pts) < self.min_points:
                h.fit = RefineFit(refiner=self.name, time_ms=(time.perf_counter() - t0) * 1e3)
                h.notes.append(f"{self.name}: only {len(pts)} observed points (< {self.min_points}); pose not refined")
            else:
                T, fit = self.refine_points(pts, library[h.obj_id], h.T_cam_obj)
                fit.time_ms = (time.perf_counter() - t0) * 1e3
                fit.refiner = self.name
                h.T_cam_obj, h.fit = T, fit
            return h

        if self.workers <= 1 and getattr(self, "threads", None) == 1 and len(hypotheses) > 1:
            # one block pinning Open3D to one thread for the frame, as the workers run in, not one
            # per hypothesis: restoring the thread count was measured at up to 6 ms a time
            with open3d_threads(1):
                return map_pinned(one, hypotheses, 1)
        return map_pinned(one, hypotheses, self.workers)

    @abstractmethod
    def refine_points(self, observed: np.ndarray, model: ObjectModel, T_init: np.ndarray
                      ) -> tuple[np.ndarray, RefineFit]:
        """Refine ``T_init`` (4x4 T_cam_obj) so that ``observed`` (N, 3) camera-frame points (m)
        lie on ``model``. Returns (T_cam_obj, fit)."""


class NoRefiner(PointRefiner):
    """Leaves the poses as they are (the 'none' baseline); still reports the fit of the pose."""

    name = "none"

    def __init__(self, inlier_dist: float = 0.005, voxel_m: float = 0.003, max_points: int | None = 1000) -> None:
        self.inlier_dist = inlier_dist
        # The fit is measured on the same voxel-subsampled points as the ICP refiners use,
        # so 'none' costs ~1 ms rather than a KD query of every masked pixel.
        self.voxel_m, self.max_points = voxel_m, max_points

    def refine_points(self, observed, model, T_init):
        from .common import fit_stats, voxel_subsample

        obs = voxel_subsample(np.asarray(observed, dtype=np.float64).reshape(-1, 3), self.voxel_m, self.max_points)
        f, rmse = fit_stats(obs, model, T_init, self.inlier_dist)
        return np.asarray(T_init, dtype=np.float64).copy(), RefineFit(fitness=f, inlier_rmse=rmse, iterations=0)

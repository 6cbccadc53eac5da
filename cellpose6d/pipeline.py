"""Pipeline: wires the stages from a PipelineConfig. The only module that knows their order:

    Frame -> segment -> estimate -> refine -> verify_and_choose -> collide -> [PoseResult]

Each stage is a public method of ``Pipeline`` (timeable on its own; ``run`` is their
composition), so the profiler measures the product's own stages. ``Pipeline`` loads
everything once (object library, networks, cell geometry) for repeated synchronous calls
from cell-controller code; ``estimate_and_refine`` is the one-shot form.
"""
from __future__ import annotations

import functools
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Iterator

import numpy as np

from . import registry
from .cell import Cell
from .config import PipelineConfig, StageConfig
from .errors import ConcurrencyError, ConfigError, InputError, IntrinsicsError, StageError, UnitsError
from .objects.model import ObjectLibrary
from .types import Frame, Hypothesis, Instance, PoseResult, VerifyScores


# Without a cell the median depth of a frame (m) must lie in this range: a bin-picking camera
# looks at parts from 10 cm to 4 m; a depth map 10x off (mm or cm read as m) falls outside.
DEFAULT_DEPTH_RANGE_M = (0.1, 4.0)
# Largest frame accepted (pixels): 1280 x 1024. Larger frames are refused before any stage
# runs (downsample them with Frame.resized): the stages scale with the pixel count, and a
# 2048 x 1536 frame took 116 s with the product default on the loaded 2-core machine.
MAX_FRAME_PIXELS = 1280 * 1024
# The frame's focal lengths and principal point must match the cell camera's within this
# fraction (of the focal length / of the image size).
INTRINSICS_RTOL = 0.05
# The fallback's second opinion refines this many of its hypotheses per part (the best
# verified ones before refinement).
SECOND_OPINION_REFINED = 2
# A flip of the main pose replaces the fallback for a part when its violation is at most this
# (a true pose stays under 0.02 on 90 % of generated instances; wrong ones measured > 0.23).
SECOND_OPINION_FLIP_MAX_VIOLATION = 0.1


def _load_objects(objects: ObjectLibrary | str | Path | list) -> ObjectLibrary:
    if isinstance(objects, ObjectLibrary):
        return objects
    from .objects.library import load_library

    if isinstance(objects, (list, tuple)):  # names of built-in parts
        return load_library("builtin").subset(list(objects))
    return load_library(str(objects))


def _ranked_classes(inst: Instance) -> bool:
    """The instance names several classes, each with its probability."""
    return len(inst.obj_ids) > 1 and len(inst.obj_probs) == len(inst.obj_ids)


def _exclusive(method):
    """Refuse a second concurrent call on the same Pipeline instead of mixing two frames'
    stage state."""
    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        if not self._busy.acquire(blocking=False):
            raise ConcurrencyError(
                f"Pipeline.{method.__name__}: this Pipeline is already running in another thread; "
                "expected one Pipeline per thread (construct one for each)")
        try:
            return method(self, *args, **kwargs)
        finally:
            self._busy.release()
    return wrapper


class Pipeline:
    """Segment, estimate, refine, verify and grasp-check the parts in a frame.

    Args:
        objects: an ObjectLibrary, "builtin", a BOP models dir / library dir, or a list of
            built-in part names.
        cell: a Cell, a cell YAML path, or None (no static geometry, no hand-eye: poses in
            the camera frame only, no approach-cone check).
        config: a PipelineConfig, a YAML path, or None for the product default
            (``PipelineConfig()``: the learned path when its weights are shipped).
        depth_range_m: (lo, hi) m the median depth of a frame must lie in (else UnitsError);
            None = from the cell (bin floor / table depth / 2 .. x 2), without a cell
            DEFAULT_DEPTH_RANGE_M.
        max_pixels: larger frames are refused (InputError; downsample with Frame.resized).
        warmup: run ``warmup()`` now, so the first ``run`` is as fast as the next.

    Threads: results are bitwise repeatable from call to call and independent of other
    Pipelines running in other threads (Open3D runs pinned and seeded under a process-wide
    lock). One Pipeline is not shared between threads: its stages keep per-call state, so a
    second thread calling ``run`` while one is running gets a ConcurrencyError. Use one
    Pipeline per thread.
    """

    def __init__(self, objects: ObjectLibrary | str | Path | list = "builtin",
                 cell: Cell | str | Path | None = None,
                 config: PipelineConfig | str | Path | None = None, *,
                 depth_range_m: tuple[float, float] | None = None, max_pixels: int = MAX_FRAME_PIXELS,
                 warmup: bool = False) -> None:
        self.library = _load_objects(objects)
        if len(self.library) == 0:
            raise InputError("object library is empty; expected at least one object")
        self.cell = Cell.from_yaml(cell) if isinstance(cell, (str, Path)) else cell
        if config is None:
            config = PipelineConfig()
        elif isinstance(config, (str, Path)):
            config = PipelineConfig.from_yaml(config)
        elif not isinstance(config, PipelineConfig):
            raise ConfigError(f"config: expected a PipelineConfig, a YAML path or None, got {type(config).__name__}")
        self.config = config
        self._set_threads(config.num_threads)
        self.segmenter = self._create("segmenter", config.segmenter)
        self.estimator = self._create("estimator", config.estimator)
        self.fallback = (self._create("estimator", config.fallback_estimator)
                         if config.fallback_estimator is not None else None)
        self.refiner = self._create("refiner", config.refiner)
        self.verifier = None
        if config.verify.enabled:
            from .verify.depth import DepthVerifier

            self.verifier = registry.build("verify", DepthVerifier, config.verify.verifier_params())
        self.grasp_filter = None
        if config.collision.enabled or config.grasps.enabled:
            from .collide.grasps import GraspFilter

            self.grasp_filter = registry.build("collision/grasps", GraspFilter, dict(
                penetration_tol=config.collision.penetration_tol, max_grasps=config.grasps.max_grasps,
                max_free_grasps=config.grasps.max_free_grasps,
                check_grasps=config.grasps.enabled, check_plausibility=config.collision.enabled,
                min_verify_score=config.verify.min_score, **{**config.collision.params, **config.grasps.params}))
        self.last_timings_ms: dict[str, float] = {}
        self._busy = threading.Lock()
        if depth_range_m is not None:
            lo, hi = (float(x) for x in depth_range_m)
            if not 0 < lo < hi:
                raise ConfigError(f"depth_range_m must be (lo, hi) metres with 0 < lo < hi, got {depth_range_m}")
            depth_range_m = (lo, hi)
        self.depth_range_m = depth_range_m
        if int(max_pixels) < 1:
            raise ConfigError(f"max_pixels must be >= 1, got {max_pixels}")
        self.max_pixels = int(max_pixels)
        # Last measured seconds per part of each stage (collide: per frame), for deadlines.
        self._part_s: dict[str, float] = {}
        self.last_timed_out = False
        if warmup:
            self.warmup()

    def _create(self, kind: str, stage: StageConfig):
        # Stages declaring ``uses_device`` take the pipeline config's device unless set per stage.
        params = dict(stage.params)
        accepted = registry.accepted_params(registry.resolve(kind, stage.name)) or set()
        if params.get("backend") == "onnx":
            # an onnxruntime session's thread count is fixed when it is made: the pipeline's,
            # unless the stage sets one (estimators, learned refiner: num_threads; segmenters: threads)
            key = next((k for k in ("num_threads", "threads") if k in accepted), None)
        else:  # a torch network's thread count within the stage's calls (estimators, learned refiner)
            key = "num_threads" if "num_threads" in accepted else None
        if key is not None and not params.get(key):
            params[key] = self.config.num_threads
        if kind == "refiner" and "workers" in accepted and "workers" not in params:
            params["workers"] = self.config.num_threads  # per-part refinement on the pipeline's threads
        return registry.create(kind, stage.name, default_device=self.config.device, **params)

    @staticmethod
    def _set_threads(n: int) -> None:
        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(max(1, int(n)))

    # -- the call ---------------------------------------------------------------------------
    def __call__(self, frame: Frame, instances: list[Instance] | None = None,
                 time_budget_ms: float | None = None) -> list[PoseResult]:
        return self.run(frame, instances, time_budget_ms=time_budget_ms)

    @_exclusive
    def run(self, frame: Frame, instances: list[Instance] | None = None,
            time_budget_ms: float | None = None) -> list[PoseResult]:
        """Poses, scores and collision-free grasps of the parts in ``frame``.

        ``time_budget_ms``: a deadline for the whole call (None = none). After segmentation the
        parts are then estimated, refined and verified one at a time while time is left; the
        collision / grasp check runs on the finished ones if its last measured time still fits.
        When the budget runs out the results so far are returned, each with ``timed_out`` set
        and a note of what was skipped (parts not reached are missing; a part that missed
        verification or the collision check is never grasp-ready). The overrun is at most one
        stage of one part (or the segmentation). With a budget, parts go through the stages
        one by one, so batched learned stages may differ from an unbudgeted call in the last
        bits.

        ``instances``: optional externally given masks (a user's detector or GT); used by the
        ``given``/``gt`` segmenters, ignored by the classical one. Results are sorted
        grasp-ready first, then by score. The stages are the public methods below, in order;
        their times (ms) are in ``last_timings_ms``. A frame with lens distortion (its
        intrinsics' or the cell camera's ``dist``) is undistorted first, given masks included
        (:mod:`cellpose6d.calibrate.undistort`); the stages themselves expect pinhole frames.
        """
        t_start = time.perf_counter()
        if time_budget_ms is not None and not (np.isfinite(time_budget_ms) and time_budget_ms > 0):
            raise InputError(f"time_budget_ms must be a positive number of milliseconds or None, got {time_budget_ms!r}")
        frame, instances = self.prepare(frame, instances)
        self._check_modalities(self.estimator, frame)  # before any stage runs
        T: dict[str, float] = {}
        self.last_timings_ms = T
        from .geometry.memo import call_memo

        # within the call: a pose verified is not ray-cast again for the collision scene, an
        # instance's points are back-projected and subsampled once for all its refinements
        with call_memo():
            insts = self.segment(frame, instances, timings=T)
            if not insts:
                return []
            self.last_timed_out = False
            if time_budget_ms is not None:
                return self._run_within(frame, insts, T, t_start + float(time_budget_ms) / 1e3,
                                        float(time_budget_ms))
            if self._prunes_classes(frame, insts):
                hyps, scores = self._classes_that_can_win(frame, insts, T)
                chosen = self.verify_and_choose(frame, insts, hyps, timings=T, scores=scores)
            else:
                hyps = self.estimate(frame, insts, timings=T)
                hyps = self.refine(frame, insts, hyps, timings=T)
                chosen = self.verify_and_choose(frame, insts, hyps, timings=T)
            return self.collide(frame, insts, chosen, timings=T)

    def prepare(self, frame: Frame, instances: list[Instance] | None = None
                ) -> tuple[Frame, list[Instance] | None]:
        """What every frame goes through before the stages: size, intrinsics (against the cell
        camera) and depth-unit checks, and lens undistortion (given masks too; the stages
        expect pinhole frames). Returns the (frame, instances) the stages take."""
        frame = self._check_frame(frame)
        from .calibrate.undistort import frame_distortion, undistort_frame

        K_dist = frame_distortion(frame, None if self.cell is None else self.cell.intrinsics)
        if K_dist is not None:
            frame, instances = undistort_frame(frame, K_dist, instances)
        return frame, instances

    # -- the stages (each adds its time in ms to ``timings`` under its name) ------------------
    def segment(self, frame: Frame, instances: list[Instance] | None = None,
                timings: dict[str, float] | None = None) -> list[Instance]:
        """Instance masks of ``frame`` (each (H, W) bool, the frame's shape); ``instances`` are
        given masks for the ``given``/``gt`` segmenters."""
        if instances is not None and not isinstance(instances, (list, tuple)):
            raise InputError(f"instances must be a list of Instance / (mask, obj) / (H, W) masks, got "
                             f"{type(instances).__name__}{getattr(instances, 'shape', '')}; a (K, H, W) stack is "
                             "not taken as K masks: pass list(stack)")
        with _timer(timings, "segment"):
            insts = self.segmenter.segment(frame, self.library, self.cell, given=instances)
        for i, inst in enumerate(insts):
            if inst.mask.shape != frame.shape:
                raise InputError(f"instance {i} mask is {inst.mask.shape}, frame is {frame.shape}")
        return insts

    def estimate(self, frame: Frame, instances: list[Instance],
                 timings: dict[str, float] | None = None) -> list[Hypothesis]:
        """Initial pose hypotheses of ``instances``: the estimator's, the fallback estimator's
        for instances it could not handle, at most ``max_candidates`` per instance."""
        with _timer(timings, "estimate"):
            self._check_modalities(self.estimator, frame)
            with _glue_threads(self.estimator):
                hyps = self.estimator.estimate(frame, instances, self.library)
            hyps = self._fallback(frame, instances, hyps)
            return top_candidates(hyps, self.config.max_candidates)

    def refine(self, frame: Frame, instances: list[Instance], hyps: list[Hypothesis],
               timings: dict[str, float] | None = None) -> list[Hypothesis]:
        """The refiner's hypotheses, one per input hypothesis, same order."""
        with _timer(timings, "refine"):
            return self.refiner.refine(frame, instances, hyps, self.library)

    def verify_and_choose(self, frame: Frame, instances: list[Instance], hyps: list[Hypothesis],
                          timings: dict[str, float] | None = None, deadline: float | None = None,
                          scores: list[VerifyScores] | None = None) -> list[tuple[Hypothesis, VerifyScores]]:
        """One (hypothesis, verification) per instance: the best verified one (by estimator
        score without a verifier); with ``flip_challenge`` each chosen pose then contends with
        its flips (timed as ``flips``; see ``_flip_challenge``); instances whose pose is in
        doubt (``_doubt``: it sees through the model on more than ``fallback_max_violation`` of
        its pixels, or verifies below ``second_opinion_below_score``) get the second opinion
        (timed as ``fallback``; ``_verified_fallback``), unless ``time.perf_counter()`` is
        past ``deadline`` by then (those hypotheses get ``extras["second_opinion_skipped"]``;
        a skipped flip challenge: ``extras["flip_challenge_skipped"]``). ``scores``: the
        verifier's scores of ``hyps`` where already taken (not verified again)."""
        from .verify.depth import best_per_instance

        if self.verifier is not None and frame.depth is None:  # RGB only: nothing to verify against
            chosen = best_per_instance(hyps, [VerifyScores(free_space_violation=0.0, score=h.score) for h in hyps])
            for h, _ in chosen:
                h.extras["unverified"] = True
                h.notes.append("verification skipped: the frame has no depth (RGB only); not grasp-ready")
            return chosen
        with _timer(timings, "verify"):
            if scores is None:
                scores = (self.verifier.verify(frame, instances, hyps, self.library) if self.verifier is not None
                          else [VerifyScores(score=h.score) for h in hyps])
            chosen = (self.verifier.choose_best(frame, instances, hyps, self.library, scores)
                      if self.verifier is not None else best_per_instance(hyps, scores))
        if self.config.flip_challenge and self.verifier is not None:
            with _timer(timings, "flips"):
                hyps, scores, chosen = self._flip_challenge(frame, instances, hyps, scores, chosen, deadline)
        if self.fallback is not None and self.config.fallback_max_violation is not None and self.verifier is not None:
            n_bad = sum(self._doubt(vs) is not None for _, vs in chosen)
            if n_bad and deadline is not None and \
                    time.perf_counter() + n_bad * self._part_s.get("fallback", 0.0) >= deadline:
                for h, vs in chosen:
                    if self._doubt(vs) is not None:
                        h.extras["second_opinion_skipped"] = True
                return chosen
            t0 = time.perf_counter()
            with _timer(timings, "fallback"):
                chosen = self._verified_fallback(frame, instances, hyps, scores, chosen)
            if n_bad:
                self._part_s["fallback"] = (time.perf_counter() - t0) / n_bad
        return chosen

    def collide(self, frame: Frame, instances: list[Instance], chosen: list[tuple[Hypothesis, VerifyScores]],
                timings: dict[str, float] | None = None, check: bool = True) -> list[PoseResult]:
        """Collision / grasp check of the chosen poses: the PoseResults, grasp-ready first,
        then by score. ``timings`` (the frame's stage times so far) also gives each result's
        share in ``timings_ms``. ``check=False`` skips the check (no grasps: not grasp-ready)."""
        T = timings if timings is not None else {}
        grasp_parts = None
        if self.config.grasps.skip_unready and self.verifier is not None:  # no grasps where they cannot be used
            grasp_parts = [not h.extras.get("unverified") and vs.score >= self.config.verify.ready_threshold(vs.averaged)
                           for h, vs in chosen]
        with _timer(T, "collide"):
            reports = (self.grasp_filter.check(frame, [h for h, _ in chosen], self.library, self.cell, instances,
                                               grasp_parts=grasp_parts)
                       if self.grasp_filter is not None and check else [None] * len(chosen))
        n = max(1, len(chosen))
        T_base_cam = self._T_base_cam(frame)
        results = []
        for (h, vs), rep in zip(chosen, reports):
            unverified = bool(h.extras.get("unverified"))
            r = PoseResult(
                obj_id=h.obj_id, T_cam_obj=h.T_cam_obj, score=float(vs.score), fit=h.fit,
                verification=None if unverified else vs,
                instance_id=h.instance_id, estimator=h.estimator, notes=list(h.notes),
                T_base_obj=None if T_base_cam is None else T_base_cam @ h.T_cam_obj,
            )
            need = self.config.verify.ready_threshold(vs.averaged)
            plausible_score = not unverified and (vs.score >= need or self.verifier is None)
            if not plausible_score and not unverified:
                r.notes.append(f"verification score {vs.score:.2f} < "
                               + (f"min_score_averaged {need} (scored on averaged depth)" if vs.averaged
                                  else f"min_score {need}"))
            if rep is not None:
                r.collision_free = rep.plausible
                r.penetration_m = rep.penetration_m
                r.grasps = rep.grasps
                r.notes.extend(rep.notes)
                if frame.depth is None:
                    r.notes.append("collision check on the poses and the cell only: the frame has no depth, so the "
                                   "checks against the observed surface were skipped")
            r.grasp_ready = bool(plausible_score and r.collision_free and len(r.grasps) > 0)
            r.timings_ms = {
                "segment": T.get("segment", 0.0) / n, "estimate": T.get("estimate", 0.0) / n,
                "refine": h.fit.time_ms if h.fit is not None else T.get("refine", 0.0) / n,
                "verify": T.get("verify", 0.0) / n, "fallback": T.get("fallback", 0.0) / n,
                "collide": rep.time_ms if rep is not None else 0.0,
            }
            results.append(r)
        results.sort(key=lambda r: (not r.grasp_ready, -r.score))
        return results

    def _prunes_classes(self, frame: Frame, insts: list[Instance]) -> bool:
        """Whether this call estimates an instance's further classes only where they can still
        win (``PipelineConfig.prune_classes``; :meth:`_classes_that_can_win`): the choice must
        be the depth verifier's score plus its class prior alone (no colour-edge term, no
        estimator-score cut of the candidates) and some instance must name several classes
        with their probabilities."""
        v = self.verifier
        return (self.config.prune_classes and v is not None and frame.depth is not None
                and self.config.max_candidates == 0 and getattr(v, "class_prior_weight", 0.0) > 0.0
                and (getattr(v, "edge_weight", 1.0) <= 0.0 or frame.rgb is None)
                and any(_ranked_classes(i) for i in insts))

    def _classes_that_can_win(self, frame: Frame, insts: list[Instance], T: dict[str, float]
                              ) -> tuple[list[Hypothesis], list[VerifyScores]]:
        """(hypotheses, their verifier scores) of ``insts``: each instance's best class is
        estimated, refined and verified first; its other classes only where they could still
        be chosen. The verifier picks the hypothesis of highest ``score + w ln p`` (``w`` its
        ``class_prior_weight``, ``p`` the class's probability, floored at 1e-3; ties by
        estimator score) and a score is at most 1, so a class whose ``1 + w ln p`` is below the
        best value reached already cannot win: dropping it leaves the choice, the second
        opinion's and the flip challenge's as they were (those only add hypotheses, and the
        value that beat the dropped class stays among them). Saves the estimate, refine and
        verify work of the unlikely classes of confidently segmented parts. A batched network
        then sees fewer crops per batch, which may move its outputs in the last bits (still
        deterministic per setting)."""
        from .verify.depth import class_prior_term

        w = float(self.verifier.class_prior_weight)

        def prior(p: float) -> float:
            return class_prior_term(p, w)

        first = [replace(i, obj_ids=i.obj_ids[:1], obj_probs=i.obj_probs[:1]) if _ranked_classes(i) else i
                 for i in insts]
        hyps = self.estimate(frame, first, timings=T)
        hyps = self.refine(frame, first, hyps, timings=T)
        with _timer(T, "verify"):
            scores = self.verifier.verify(frame, insts, hyps, self.library)
        probs = {i.instance_id: dict(zip(i.obj_ids, i.obj_probs)) for i in insts if _ranked_classes(i)}
        reached: dict[int, float] = {}
        for h, s in zip(hyps, scores):
            if h.instance_id in probs:
                v = s.score + prior(probs[h.instance_id].get(h.obj_id, 0.0))
                reached[h.instance_id] = max(reached.get(h.instance_id, -np.inf), v)
        rest = []
        for i in insts:
            if i.instance_id not in probs:
                continue
            best = reached.get(i.instance_id, -np.inf)
            keep = [(c, p) for c, p in zip(i.obj_ids[1:], i.obj_probs[1:]) if 1.0 + prior(p) >= best]
            if keep:
                rest.append(replace(i, obj_ids=[c for c, _ in keep], obj_probs=[p for _, p in keep]))
        if rest:
            more = self.estimate(frame, rest, timings=T)
            more = self.refine(frame, rest, more, timings=T)
            with _timer(T, "verify"):
                scores = scores + self.verifier.verify(frame, insts, more, self.library)
            hyps = hyps + more
        return hyps, scores

    def _run_within(self, frame: Frame, insts: list[Instance], T: dict[str, float], deadline: float,
                    budget_ms: float) -> list[PoseResult]:
        """``run`` under a deadline (perf_counter seconds): part by part, each stage started
        only when its last measured time per part still fits (see ``run``)."""
        from .verify.depth import best_per_instance

        est = self._part_s

        def fits(stage: str) -> bool:
            return time.perf_counter() + est.get(stage, 0.0) < deadline

        def timed(stage: str, fn):
            before = T.get(stage, 0.0)
            out = fn()
            est[stage] = (T.get(stage, 0.0) - before) / 1e3
            return out

        chosen: list[tuple[Hypothesis, VerifyScores]] = []
        partial: dict[int, str] = {}  # instance_id -> what it missed
        unchallenged = False  # a flip challenge was skipped (noted on the part; still grasp-ready)
        done = 0
        for inst in insts:
            if not fits("estimate"):
                break
            done += 1
            hyps = timed("estimate", lambda: self.estimate(frame, [inst], timings=T))
            if not fits("refine"):
                partial[inst.instance_id] = "not refined or verified"
            else:
                hyps = timed("refine", lambda: self.refine(frame, [inst], hyps, timings=T))
                if fits("verify"):
                    got = timed("verify", lambda: self.verify_and_choose(frame, [inst], hyps, timings=T,
                                                                          deadline=deadline))
                    if any(h.extras.get("second_opinion_skipped") for h, _ in got):
                        partial[inst.instance_id] = "its pose sees through the model and the fallback was skipped"
                    unchallenged |= any(h.extras.get("flip_challenge_skipped") for h, _ in got)
                    chosen += got
                    continue
                partial[inst.instance_id] = "refined but not verified"
            # Unverified: the estimator's choice, never grasp-ready.
            chosen += best_per_instance(hyps, [VerifyScores(score=h.score) for h in hyps])
        # The collision check cannot be split per part: run it only if its last time still fits.
        checked = self.grasp_filter is not None and bool(chosen) and fits("collide")
        results = self.collide(frame, insts, chosen, timings=T, check=checked)
        if checked:
            est["collide"] = T.get("collide", 0.0) / 1e3
        unchecked = self.grasp_filter is not None and not checked
        timed_out = done < len(insts) or bool(partial) or unchecked or unchallenged
        self.last_timed_out = timed_out
        for r in results:
            if r.instance_id in partial:
                r.grasp_ready = False
                if not partial[r.instance_id].startswith("its pose"):
                    r.verification = None
                r.notes.append(f"time budget {budget_ms:.0f} ms ran out: {partial[r.instance_id]}")
            elif unchecked:
                r.grasp_ready = False
                r.notes.append(f"time budget {budget_ms:.0f} ms ran out: not collision-checked (no grasps)")
            if timed_out:
                r.timed_out = True
                if done < len(insts):
                    r.notes.append(f"time budget {budget_ms:.0f} ms ran out after {done} of {len(insts)} parts")
        results.sort(key=lambda r: (not r.grasp_ready, -r.score))
        return results

    def warmup(self, frame: Frame | None = None, instances: list | None = None) -> float:
        """One call that fills every cache the first real call would otherwise fill (per-model
        surface samples, KD-trees, FPFH features, ray-casting scenes and BVHs, the cell's
        static scene, torch's first-call allocations), so that call is not slower than the
        next. ``frame``: a representative frame (best: one from the cell's camera, with its
        ``instances`` for the given-mask segmenters); None renders one with every library
        object lying on the bin floor (or 0.7 m away without a cell). The fallback estimator
        runs on it too. Returns the time taken (ms)."""
        t0 = time.perf_counter()
        if frame is None:
            frame, instances = self._warmup_frame()
        self.run(frame, instances)
        if self.fallback is not None:  # normally only run on doubtful parts
            f, given = self.prepare(frame, instances)
            insts = self.segment(f, given)
            if insts:
                self.refine(f, insts, self.fallback.estimate(f, insts, self.library))
        return (time.perf_counter() - t0) * 1e3

    def _warmup_frame(self) -> tuple[Frame, list[Instance]]:
        """A rendered frame (depth + flat-coloured RGB) with every library object side by side,
        fronto-parallel background at the bin floor depth, and its instance masks."""
        from .render.raycast import Renderer
        from .types import CameraIntrinsics

        K = self.cell.intrinsics if self.cell is not None else CameraIntrinsics(600.0, 600.0, 319.5, 239.5, 640, 480)
        z_floor = self._floor_depth()
        models = list(self.library)
        n = len(models)
        poses = []
        for i, m in enumerate(models):
            u = (i + 0.5) * K.width / n
            z = z_floor - 0.5 * m.diameter
            T = np.eye(4)
            T[:3, 3] = [(u - K.cx) * z / K.fx, 0.0, z]
            poses.append(T)
        out = Renderer([m.mesh for m in models]).render(poses, K)
        depth = np.where(out.depth > 0, out.depth, np.float32(z_floor)).astype(np.float32)
        rgb = np.full((K.height, K.width, 3), 90, np.uint8)
        insts = []
        for i, m in enumerate(models):
            mask = out.ids == i
            rgb[mask] = m.color
            if mask.sum() >= 50:
                insts.append(Instance(mask, [m.name], source="warmup", instance_id=i))
        T_base_cam = None if self.cell is None else self.cell.T_base_cam
        return Frame(depth, K, rgb=rgb, T_base_cam=T_base_cam, frame_id="warmup"), insts

    def _floor_depth(self) -> float:
        """Camera z (m) of the bin floor's centre (else the table's centre; 0.7 without a cell
        or hand-eye): where the warm-up frame's parts lie. Not the nearest table corner: on an
        oblique camera that is far nearer than the parts and fails the depth-unit check."""
        c = self.cell
        if c is not None and c.T_base_cam is not None:
            p = (c.bin.T_base_bin @ np.array([0.0, 0.0, c.bin.floor, 1.0]) if c.bin is not None else
                 np.array([*c.table.centre_xy, c.table.height, 1.0]) if c.table is not None else None)
            if p is not None:
                z = float((np.linalg.inv(c.T_base_cam) @ p)[2])
                if z > 0.05:
                    return z
        return 0.7

    def with_stages(self, estimator=None, refiner=None) -> "Pipeline":
        """A Pipeline sharing this one's library, cell, segmenter, verifier, fallback and grasp
        filter, with another estimator and/or refiner instance (None = keep this one's); builds
        nothing (the profiler runs several combinations through one set of stages)."""
        import copy

        p = copy.copy(self)
        p.estimator = self.estimator if estimator is None else estimator
        p.refiner = self.refiner if refiner is None else refiner
        p.last_timings_ms = {}
        p._busy = threading.Lock()
        return p

    # -- helpers ----------------------------------------------------------------------------
    def _check_frame(self, frame: Frame) -> Frame:
        if not isinstance(frame, Frame):
            raise InputError(f"expected a cellpose6d.Frame, got {type(frame).__name__}")
        K = frame.intrinsics
        if K.width * K.height > self.max_pixels:
            raise InputError(f"frame is {K.width}x{K.height} = {K.width * K.height / 1e6:.1f} MP, more than "
                             f"max_pixels {self.max_pixels / 1e6:.1f} MP; expected a downsampled frame "
                             "(Frame.resized(s)) or a larger Pipeline(max_pixels=...)")
        if self.cell is not None:
            C = self.cell.intrinsics
            if (K.width, K.height) != (C.width, C.height):
                raise IntrinsicsError(
                    f"frame is {K.width}x{K.height} but the cell's camera is {C.width}x{C.height}; "
                    "pass a frame from the cell's camera or a matching cell file")
            tol_f, tol_c = INTRINSICS_RTOL * max(C.fx, C.fy), INTRINSICS_RTOL * max(C.width, C.height)
            if (abs(K.fx - C.fx) > tol_f or abs(K.fy - C.fy) > tol_f or abs(K.cx - C.cx) > tol_c
                    or abs(K.cy - C.cy) > tol_c):
                raise IntrinsicsError(
                    f"frame intrinsics (fx {K.fx:.1f}, fy {K.fy:.1f}, cx {K.cx:.1f}, cy {K.cy:.1f}) differ from the "
                    f"cell camera's (fx {C.fx:.1f}, fy {C.fy:.1f}, cx {C.cx:.1f}, cy {C.cy:.1f}) by more than "
                    f"{INTRINSICS_RTOL:.0%}; expected a frame from the cell's camera or a matching cell file")
        self._check_depth_units(frame)
        return frame

    def plausible_depth_range(self, frame: Frame | None = None) -> tuple[float, float]:
        """(lo, hi) m the median valid depth of a frame must lie in: ``depth_range_m`` when
        given, else the cell's (bin floor / table top depth / 2 .. x 2, with the frame's
        hand-eye pose when it carries one), else DEFAULT_DEPTH_RANGE_M."""
        if self.depth_range_m is not None:
            return self.depth_range_m
        if self.cell is not None:
            cell = self.cell
            T = None if frame is None or frame.T_base_cam is None else np.asarray(frame.T_base_cam, dtype=np.float64)
            # A fixed camera sends the same pose every frame: the range is computed once per
            # (cell, pose) (~1 ms of re-posing the cell otherwise).
            own = cell.T_base_cam
            key = (cell, cell.bin, cell.table, None if own is None else np.asarray(own).tobytes(),
                   None if cell.bin is None else np.asarray(cell.bin.T_base_bin).tobytes(),
                   None if T is None else T.tobytes())
            hit = getattr(self, "_depth_range_cache", None)
            if hit is not None and all(a is b for a, b in zip(hit[0][:3], key[:3])) and hit[0][3:] == key[3:]:
                r = hit[1]
            else:
                if T is not None:
                    cell = cell.with_camera(cell.intrinsics, frame.T_base_cam)
                r = cell.plausible_depth_range()
                self._depth_range_cache = (key, r)
            if r is not None:
                return r
        return DEFAULT_DEPTH_RANGE_M

    def _check_depth_units(self, frame: Frame) -> None:
        if frame.depth is None:
            return
        sub = frame.depth[::4, ::4]  # the median of a 1/16 subsample: ~0.2 ms at 640x480
        valid = sub[sub > 0]
        if valid.size == 0:
            return
        med = float(np.median(valid))
        lo, hi = self.plausible_depth_range(frame)
        if not lo <= med <= hi:
            guess = "millimetres or centimetres" if med > hi else "metres divided by 10 or more"
            raise UnitsError(
                f"median depth {med:.3f} m is implausible for this cell (expected {lo:.2f}-{hi:.2f} m from the "
                f"camera to the bin / table); is the depth in {guess}? expected metres (Frame.from_raw(raw, "
                "depth_scale_m=...)); without a cell pass Pipeline(depth_range_m=(lo, hi))")

    def _T_base_cam(self, frame: Frame) -> np.ndarray | None:
        if frame.T_base_cam is not None:
            return frame.T_base_cam
        return None if self.cell is None else self.cell.T_base_cam

    @staticmethod
    def _lacks(est, frame: Frame) -> str:
        """What of depth / RGB the estimator needs and the frame lacks ("" = nothing)."""
        return " and ".join(n for n, need, have in (("depth", est.needs_depth, frame.depth is not None),
                                                    ("RGB", est.needs_rgb, frame.rgb is not None)) if need and not have)

    @classmethod
    def _check_modalities(cls, est, frame: Frame) -> None:
        lacks = cls._lacks(est, frame)
        if lacks:
            raise StageError(f"estimator {est.name!r} needs {lacks} but the frame has none")

    def _fallback(self, frame: Frame, insts: list[Instance], hyps: list[Hypothesis]) -> list[Hypothesis]:
        """Re-run instances the main estimator could not handle (score 0) with the fallback."""
        if self.fallback is None:
            return hyps
        failed = {h.instance_id for h in hyps if h.score <= 0.0}
        have = {h.instance_id for h in hyps}
        failed |= {i.instance_id for i in insts} - have
        if not failed:
            return hyps
        redo = [i for i in insts if i.instance_id in failed]
        lacks = self._lacks(self.fallback, frame)
        if lacks:
            for h in hyps:
                if h.instance_id in failed:
                    h.notes.append(f"fallback {self.fallback.name} skipped: it needs {lacks}, the frame has none")
            return hyps
        extra = self.fallback.estimate(frame, redo, self.library)
        for h in extra:
            h.notes.append(f"fallback to {self.fallback.name} (main estimator {self.estimator.name} failed)")
        return [h for h in hyps if h.instance_id not in failed] + extra

    def _flip_challenge(self, frame: Frame, insts: list[Instance], hyps: list[Hypothesis],
                        scores: list[VerifyScores], chosen: list[tuple[Hypothesis, VerifyScores]],
                        deadline: float | None = None
                        ) -> tuple[list[Hypothesis], list[VerifyScores], list[tuple[Hypothesis, VerifyScores]]]:
        """Every chosen pose against its plausible half-turn flips (``plausible_flips``: not
        the part's declared symmetries; parts without any are skipped), each flip refined by
        the pipeline's refiner and verified; ``choose_best`` over all of an instance's
        hypotheses decides. Returns (hyps, scores) with the flips appended and the new choice.
        The challenged hypotheses get ``extras["flips_offered"]`` (the second opinion does not
        try them again). Skipped, with a note, when the last measured time per part would
        pass ``deadline``."""
        from .estimate.hypotheses import plausible_flips

        todo = [h for h, _ in chosen if plausible_flips(self.library[h.obj_id])]
        if not todo:
            return hyps, scores, chosen
        if deadline is not None and time.perf_counter() + len(todo) * self._part_s.get("flips", 0.0) >= deadline:
            for h in todo:
                h.extras["flip_challenge_skipped"] = True
                h.notes.append("flip challenge skipped: the time budget ran out")
            return hyps, scores, chosen
        t0 = time.perf_counter()
        flips = [flipped(h, F, f"flip challenge: {label} of the chosen pose", flip_challenge=label, flips_offered=True)
                 for h in todo for label, F in plausible_flips(self.library[h.obj_id])]
        for h in todo:
            h.extras["flips_offered"] = True
        flips = self.refiner.refine(frame, insts, flips, self.library)
        hyps = list(hyps) + flips
        scores = list(scores) + self.verifier.verify(frame, insts, flips, self.library)
        chosen = self.verifier.choose_best(frame, insts, hyps, self.library, scores)
        self._part_s["flips"] = (time.perf_counter() - t0) / len(todo)
        return hyps, scores, chosen

    def _doubt(self, vs: VerifyScores) -> str | None:
        """Why a chosen pose gets the second opinion (None: it does not): it sees through the
        model on more than ``fallback_max_violation`` of its pixels, or verifies below
        ``second_opinion_below_score``."""
        tau = float(self.config.fallback_max_violation)
        if vs.free_space_violation > tau:
            return f"saw through the model on {vs.free_space_violation:.0%} of its pixels (> {tau:.0%})"
        floor = self.config.second_opinion_below_score
        if floor is not None and vs.score < floor:
            return f"verified at {vs.score:.2f} (< {floor:.2f})"
        return None

    def _mask_variant_hypotheses(self, frame: Frame, insts: list[Instance], todo: list[Hypothesis],
                                 why: dict[int, str]) -> list[Hypothesis]:
        """The main estimator's poses of each part of ``todo`` (its chosen hypotheses) from its
        mask seen other ways (:func:`~cellpose6d.estimate.hypotheses.mask_variants`: eroded,
        dilated, halves), for its class; the ``second_opinion_variants`` that verify best as
        they are, per part (unrefined; the caller refines them against the whole mask)."""
        from .estimate.hypotheses import mask_variants

        by_id = {i.instance_id: i for i in insts}
        var, labels = [], []
        for h in todo:
            inst = by_id.get(h.instance_id)
            if inst is None:
                continue
            for label, m in mask_variants(inst.mask):
                var.append(Instance(mask=m, obj_ids=[h.obj_id], instance_id=inst.instance_id, source=inst.source))
                labels.append(label)
        if not var:
            return []
        with _glue_threads(self.estimator):
            got = self.estimator.estimate(frame, var, self.library)
        out = []
        for hv, label in zip(got, labels):  # one hypothesis per (variant, its one class), in order
            if hv.score > 0.0:
                hv.notes.append(f"second opinion: the pose from the mask's {label}, for the pose that "
                                f"{why[hv.instance_id]}")
                hv.extras["second_opinion"] = f"mask {label}"
                out.append(hv)
        return self._best_unrefined(frame, insts, out, self.config.second_opinion_variants)

    def _best_unrefined(self, frame: Frame, insts: list[Instance], cands: list[Hypothesis], k: int
                        ) -> list[Hypothesis]:
        """The ``k`` hypotheses of each instance among ``cands`` that verify best as they are
        (ties: the earlier), order kept: verifying is cheap, refining is not."""
        if not cands:
            return []
        pre = self.verifier.verify(frame, insts, cands, self.library)
        return top_candidates(cands, k, key=lambda i: (-pre[i].score, i))

    def _verified_fallback(self, frame: Frame, insts: list[Instance], hyps: list[Hypothesis],
                           scores: list[VerifyScores], chosen: list[tuple[Hypothesis, VerifyScores]]
                           ) -> list[tuple[Hypothesis, VerifyScores]]:
        """Second opinion for the instances whose chosen pose is in doubt (:meth:`_doubt`: it
        violates free space by more than ``fallback_max_violation`` or verifies below
        ``second_opinion_below_score``), cheapest first: the half-turn flips of that pose
        about the part's principal axes (a partial view fits a part turned round almost as
        well), the ``second_opinion_turns`` of its other look-alike turns and the
        ``second_opinion_variants`` of the main estimator's poses from its mask variants that
        verify best unrefined, all refined and verified; for the instances still in doubt, the
        fallback estimator's hypotheses, verified as they come (polished), the best
        ``SECOND_OPINION_REFINED`` of each instance refined and verified again (the search
        ends for an instance once its choice sees through the model on at most
        ``SECOND_OPINION_FLIP_MAX_VIOLATION`` of its pixels and verifies at
        ``second_opinion_below_score`` or above; parts whose flips the flip challenge offered
        get no flips or turns here; with ``second_opinion_fallback`` off the fallback estimator
        is not asked). The best verified hypothesis per instance wins
        (``DepthVerifier.choose_best``: close ones decided by colour edges where configured)."""
        from .estimate.hypotheses import lookalike_turns, plausible_flips

        bad = {h.instance_id: why for h, vs in chosen if (why := self._doubt(vs)) is not None}
        if not bad:
            return chosen
        hyps, scores = list(hyps), list(scores)
        flips, turns = [], []
        for h, vs in chosen:
            if h.instance_id in bad and not h.extras.get("flips_offered"):
                note = f"of the pose that {bad[h.instance_id]}"
                for label, F in plausible_flips(self.library[h.obj_id]):
                    flips.append(flipped(h, F, f"second opinion: {label} {note}", second_opinion=label))
                if self.config.second_opinion_turns > 0:
                    for label, F in lookalike_turns(self.library[h.obj_id]):
                        turns.append(flipped(h, F, f"second opinion: {label} {note}", second_opinion=label))
        flips += self._best_unrefined(frame, insts, turns, self.config.second_opinion_turns)
        if self.config.second_opinion_variants > 0:
            flips += self._mask_variant_hypotheses(frame, insts, [h for h, _ in chosen if h.instance_id in bad], bad)
        if flips:
            flips = self.refiner.refine(frame, insts, flips, self.library)
            hyps += flips
            scores += self.verifier.verify(frame, insts, flips, self.library)
            chosen = self.verifier.choose_best(frame, insts, hyps, self.library, scores)
            # A flip ends the search only when it explains the view as a true pose does; a
            # half-right flip (violation between that and tau) still gets the fallback.
            floor = self.config.second_opinion_below_score
            bad = {h.instance_id: bad[h.instance_id] for h, vs in chosen
                   if h.instance_id in bad and (vs.free_space_violation > SECOND_OPINION_FLIP_MAX_VIOLATION
                                                or (floor is not None and vs.score < floor))}
            if not bad:
                return chosen
        if not self.config.second_opinion_fallback:
            return chosen
        redo = [i for i in insts if i.instance_id in bad]
        extra = self.fallback.estimate(frame, redo, self.library)
        # Refine only the hypotheses that already verify best: the fallback offers several per
        # part (restart modes, flips), most of them far off, and refining costs ~20 ms each.
        pre = self.verifier.verify(frame, insts, extra, self.library)
        best = top_candidates(extra, SECOND_OPINION_REFINED, key=lambda k: (-pre[k].score, -extra[k].score))
        extra = self.refiner.refine(frame, redo, best, self.library)
        for h in extra:
            h.notes.append(f"fallback to {self.fallback.name}: {self.estimator.name}'s pose {bad[h.instance_id]}")
        extra_scores = self.verifier.verify(frame, insts, extra, self.library)
        return self.verifier.choose_best(frame, insts, hyps + extra, self.library, scores + extra_scores)

    def close(self) -> None:
        """Release stage resources (nothing runs in the background; kept for symmetry)."""
        for st in (self.segmenter, self.estimator, self.refiner, self.fallback):
            if hasattr(st, "close"):
                st.close()

    def __enter__(self) -> "Pipeline":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def flipped(h: Hypothesis, F: np.ndarray, note: str, **extras) -> Hypothesis:
    """``h`` turned by the object-frame transform ``F`` (4, 4): pose ``T_cam_obj @ F``, same
    object, instance, score, estimator and crop, ``note`` added to its notes, ``extras`` to its extras."""
    return Hypothesis(obj_id=h.obj_id, T_cam_obj=h.T_cam_obj @ F, score=h.score, instance_id=h.instance_id,
                      estimator=h.estimator, notes=h.notes + [note], extras={**h.extras, **extras}, crop=h.crop)


def top_candidates(hyps: list[Hypothesis], k: int, key=None) -> list[Hypothesis]:
    """At most ``k`` hypotheses per instance, order kept: the first by ``key`` (a function of
    the index into ``hyps``; default: highest estimator score first), ties by position."""
    if k <= 0:
        return hyps
    if key is None:
        key = lambda i: -hyps[i].score  # noqa: E731
    by_inst: dict[int, list[int]] = {}
    for i, h in enumerate(hyps):
        by_inst.setdefault(h.instance_id, []).append(i)
    keep = set()
    for idx in by_inst.values():
        keep.update(sorted(idx, key=key)[:k])
    return [h for i, h in enumerate(hyps) if i in keep]


@contextmanager
def _glue_threads(stage) -> Iterator[None]:
    """torch on one thread (this thread's setting; restored after) around an estimator whose
    network runs in onnxruntime (``backend == "onnx"``, its own fixed thread count): torch is
    left with the small tensor ops around the graph (crop batches, farthest point sampling,
    k-NN searches, pose fits), for which waking a second OpenMP thread per op costs more than
    it saves, most of all when another process holds a core. Each of those ops gives the same
    result on any thread count. (The segmenters set their own torch thread count.)"""
    torch = sys.modules.get("torch")
    if torch is None or getattr(stage, "backend", None) != "onnx" or torch.get_num_threads() == 1:
        yield
        return
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(prev)


@contextmanager
def _timer(out: dict[str, float] | None, key: str) -> Iterator[None]:
    t0 = time.perf_counter()
    try:
        yield
    finally:
        if out is not None:
            out[key] = out.get(key, 0.0) + (time.perf_counter() - t0) * 1e3


def estimate_and_refine(frame: Frame, objects: ObjectLibrary | str | Path | list = "builtin",
                        cell: Cell | str | Path | None = None,
                        config: PipelineConfig | str | Path | None = None,
                        instances: list[Instance] | None = None) -> list[PoseResult]:
    """One-shot: build a Pipeline and run it on ``frame``. For repeated calls keep a Pipeline."""
    with Pipeline(objects, cell, config) as p:
        return p.run(frame, instances)

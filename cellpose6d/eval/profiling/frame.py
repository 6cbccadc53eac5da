"""One frame of the profiler through the product pipeline's own stages.

Per frame (``pipeline_sample``)::

    Pipeline.prepare + Pipeline.segment once (GT masks or the pipeline's own segmenter)
    for each estimator:   H = Pipeline.estimate(frame)                 (timed once)
        for each refiner (x iterations):
            Pipeline.refine(copy of H) -> Pipeline.verify_and_choose    (timed per combination)
            [-> Pipeline.collide, with a cell]
            -> the chosen pose of each instance assigned to GT instances, BOP CSV rows, failures,
               the BOP CSV rows against every BOP target of their object (bop_toolkit's matching)
    errors vs ground truth per GT instance (``scoring.score_task``, here or in a metric worker)

The pose a combination reports for an instance is the one the product reports
(``cellpose6d predict`` with the same estimator, refiner and masks). Oracle estimators
(``gt``, ``gt-perturb``) are references for the refiners: every sample is refined and kept,
none is verified or chosen.

Pairing is checked, not assumed: each instance record carries ``init_hash``, a hash of the
initial pose the refiner received (``pose_hash``); the estimator's hypotheses are re-hashed
after every refiner so a refiner that mutates its input is caught.

Records (plain JSON-able dicts): one ``{"type": "result"}`` per (frame, combination) with its
``stage_ms`` (the Pipeline's stage names) and one ``{"type": "frame"}`` per frame with its
wall time split into pipeline stages, metric computation and the rest (the profiler's own
bookkeeping): ``wall_ms`` (this process's time on the frame, metrics included only when
computed here), ``stage_ms``, ``metrics_ms`` (where they ran), ``metrics_in_worker``,
``metrics_wait_ms`` (time blocked on a metric worker), ``load_ms``, ``rss_mb``,
``peak_rss_mb``, ``pid``, and with segmented masks (``masks="auto"``) ``segmentation``: the
segment stage's instance-segmentation counts (``segmentation_counts``).
"""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import os
import resource
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Iterable

import numpy as np

from ...data.bop import gt_instances
from ...types import Frame, Hypothesis, Instance, VerifyScores
from ..scoring import MetricJob, MetricTask, describe_error, score_task
from .spec import Combination, ProfileConfig
from .stages import OracleEstimator, Stages, seed_everything, stage_seed

if TYPE_CHECKING:
    from ...objects.model import ObjectLibrary

MASK_MATCH_IOU = 0.5


def pose_hash(T: np.ndarray) -> str:
    """12-hex hash of a 4x4 pose rounded to 1e-9 (m / rotation entries)."""
    a = np.round(np.asarray(T, dtype=np.float64), 9) + 0.0  # +0.0 folds -0.0 into 0.0
    return hashlib.sha1(a.tobytes()).hexdigest()[:12]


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


def copy_hyps(hyps: list[Hypothesis]) -> list[Hypothesis]:
    out = []
    for h in hyps:
        c = copy.copy(h)
        c.T_cam_obj = np.array(h.T_cam_obj, dtype=np.float64, copy=True)
        c.notes, c.extras = list(h.notes), dict(h.extras)
        c.fit = copy.copy(h.fit)
        out.append(c)
    return out


@dataclass
class PendingFrame:
    """A frame whose pipeline has run and whose metrics are still to compute: its records
    (result records, the frame record last), the instance records waiting for errors and, in
    the same order, ``task.jobs``."""

    records: list[dict]
    targets: list[dict]
    task: MetricTask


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
    """``profile_sample`` up to the metrics: the pipeline's stages for every combination, and the
    chosen poses assigned to GT instances; the errors are left to ``score_task`` on the
    returned ``task``."""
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
    gts = [g for g in sample.gt if g.obj_id in lib]
    given, _ = gt_instances(sample, lib, min_px=cfg.min_mask_px)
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

    def seed(label: str) -> int:
        s = stage_seed(cfg.seed, sample.scene_id, sample.im_id, label)
        seed_everything(s)
        return s

    # -- segment (once per frame, shared by every combination) ----------------------------
    t_seg: dict[str, float] = {}
    seed("segment")
    t0 = time.perf_counter()
    where = "prepare"
    try:
        # the frame checks and undistortion of Pipeline.run (untimed there too)
        frame, given = stages.pipeline.prepare(frame, given)
        task.depth, task.intrinsics = (frame.depth if cfg.bop_metrics else None), frame.intrinsics
        where = "segment"
        insts = stages.pipeline.segment(frame, given, timings=t_seg)
    except Exception as e:  # noqa: BLE001
        t_seg.setdefault("segment", (time.perf_counter() - t0) * 1e3)
        fail_all(combos, where, e, t_seg)
        insts = None
    stage_ms_total += t_seg["segment"]
    gt_to_inst = match_instances(insts or [], gts, cfg.masks) if insts is not None else {}
    seg = None if insts is None or cfg.masks == "gt" else segmentation_counts(insts, gts, lib, t_seg["segment"])
    for est_label in ([] if insts is None else list(dict.fromkeys(c.estimator for c in combos))):
        est = stages.estimators[est_label]
        oracle = isinstance(est, OracleEstimator)
        est_combos = [c for c in combos if c.estimator == est_label]
        t_est = dict(t_seg)
        s = seed(f"estimate/{est_label}")
        t0 = time.perf_counter()
        try:
            if oracle:
                hyps = est.hypotheses(gts, gt_to_inst, lib, np.random.default_rng(s))
                t_est["estimate"] = (time.perf_counter() - t0) * 1e3
            else:  # as Pipeline.run: nothing after an empty segmentation
                hyps = stages.pipeline_for(est_label).estimate(frame, insts, timings=t_est) if insts else []
        except Exception as e:  # noqa: BLE001
            t_est.setdefault("estimate", (time.perf_counter() - t0) * 1e3)
            stage_ms_total += t_est["estimate"]
            fail_all(est_combos, "estimate", e, t_est)
            continue
        stage_ms_total += t_est.get("estimate", 0.0)
        init_hashes = [pose_hash(h.T_cam_obj) for h in hyps]
        hyps_pristine = copy_hyps(hyps)
        for c in est_combos:
            pipe = stages.pipeline_for(est_label, (c.refiner, c.iterations))
            t = dict(t_est)
            n_before = sum(t.values())
            seed(f"refine/{c.refiner}")
            h_in = copy_hyps(hyps)
            where = "refine"
            try:
                refined = pipe.refine(frame, insts, h_in, timings=t) if h_in else []
                if [pose_hash(h.T_cam_obj) for h in hyps] != init_hashes:
                    # The refiner mutated the shared hypotheses: later refiners would not be paired.
                    hyps = copy_hyps(hyps_pristine)
                    raise _Unpaired("refiner modified its input hypotheses in place (pairing broken)")
                if len(refined) != len(hyps):
                    raise _Unpaired(f"refiner returned {len(refined)} hypotheses for {len(hyps)}")
                if oracle:  # references for the refiners: every sample kept, none chosen
                    chosen: list[tuple[Hypothesis, VerifyScores | None]] = [(h, None) for h in refined]
                    ready: dict[int, bool] = {}
                else:
                    where = "verify"
                    seed(f"verify/{c.refiner}")
                    chosen = pipe.verify_and_choose(frame, insts, refined, timings=t) if refined else []
                    ready = {}
                    if pipe.grasp_filter is not None and chosen:
                        where = "collide"
                        ready = {r.instance_id: r.grasp_ready for r in pipe.collide(frame, insts, chosen, timings=t)}
            except Exception as e:  # noqa: BLE001
                stage_ms_total += sum(t.values()) - n_before
                fail_all([c], where, f"StageError: {e}" if isinstance(e, _Unpaired) else e, t)
                continue
            stage_ms_total += sum(t.values()) - n_before
            results.append(_assign(lib, cfg, base, c, gts, gt_to_inst, hyps, refined, chosen, ready, init_hashes, t,
                                   oracle, pending))
    # rss / metric fields: set by finish_frame
    results.append({"type": "frame", **base, "wall_ms": (time.perf_counter() - t_frame) * 1e3,
                    "stage_ms": stage_ms_total, "metrics_ms": 0.0, "metrics_wait_ms": 0.0,
                    "metrics_in_worker": False, "combos": [c.key for c in combos], "segmentation": seg,
                    "rss_mb": 0.0, "peak_rss_mb": 0.0, "pid": os.getpid()})
    return pending


def segmentation_counts(insts: list[Instance], gts: list, lib: "ObjectLibrary", ms: float) -> dict:
    """The segment stage's instance-segmentation counts of this frame against the GT visible
    masks (``eval.segmentation.match_frame``), as a JSON-able dict of SegCounts fields."""
    from ..segmentation import GTMask, match_frame

    gt = [GTMask(g.mask_visib, lib[g.obj_id].name, 1.0 if g.visib_fract is None else float(g.visib_fract))
          for g in gts if g.mask_visib is not None]
    return dataclasses.asdict(match_frame(insts, gt, ms=ms))


class _Unpaired(Exception):
    """A refiner broke the pairing contract (mutated or dropped hypotheses)."""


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
            gt_to_inst: dict[int, int], hyps: list[Hypothesis], refined: list[Hypothesis],
            chosen: list[tuple[Hypothesis, VerifyScores | None]], ready: dict[int, bool], init_hashes: list[str],
            t: dict, keep_all_samples: bool, pending: PendingFrame) -> dict:
    """Assign the chosen poses (one per instance; every sample for an oracle) to GT instances:
    the result record of combination ``c``; the errors of its detected instances are queued
    on ``pending`` (copies of the poses). ``score`` is the verification score where the
    pipeline verified (the product's PoseResult.score), else the hypothesis score."""
    n_h = max(1, len(refined))
    per_obj_est = t.get("estimate", 0.0) / max(1, len({h.instance_id for h in hyps}))
    index_of = {id(h): k for k, h in enumerate(refined)}  # a chosen pose not in it: the fallback's
    by_inst: dict[int, list[tuple[Hypothesis, VerifyScores | None]]] = {}
    for h, vs in chosen:
        by_inst.setdefault(h.instance_id, []).append((h, vs))
    matched: set[int] = set()
    instances = []
    for g in gts:
        iid = gt_to_inst.get(g.gt_index)
        name = lib[g.obj_id].name
        if iid is None:
            why = "not segmented" if cfg.masks == "auto" else "mask missing or dropped by the segmenter"
            instances.append(_miss(g, why, lib[g.obj_id].diameter))
            continue
        cand = by_inst.get(iid, [])
        if not cand:
            notes = [n for h in hyps if h.instance_id == iid for n in h.notes]
            instances.append(_miss(g, "no hypothesis" + (f" ({notes[0]})" if notes else ""), lib[g.obj_id].diameter))
            continue
        if keep_all_samples:
            cand = [hv for hv in cand if hv[0].obj_id == name]
        elif cand[0][0].obj_id != name:
            instances.append(_miss(g, f"wrong object ({cand[0][0].obj_id} chosen)", lib[g.obj_id].diameter))
            continue
        model = lib[g.obj_id]
        matched.add(iid)
        for s, (h, vs) in enumerate(cand):
            k = index_of.get(id(h))
            h0 = None if k is None else hyps[k]
            rec = {"gt_index": int(g.gt_index), "obj_id": int(g.obj_id), "visib_fract": _fin(g.visib_fract),
                   "sample": s, "detected": True, "reason": None,
                   "init_hash": None if k is None else init_hashes[k],
                   "T_init": None if h0 is None else _pose_list(h0.T_cam_obj), "T_est": _pose_list(h.T_cam_obj),
                   "score": float(h.score if vs is None else vs.score), "diameter_m": float(model.diameter),
                   "symmetric": bool(model.adds_symmetric),
                   "estimate_ms": per_obj_est,
                   "refine_ms": float(h.fit.time_ms) if h.fit is not None else t.get("refine", 0.0) / n_h,
                   "fit": None if h.fit is None else {"fitness": float(h.fit.fitness),
                                                     "rmse_m": _fin(h.fit.inlier_rmse),
                                                     "iterations": int(h.fit.iterations)},
                   "grasp_ready": ready.get(iid),
                   "notes": list(h.notes)}
            pending.targets.append(rec)
            pending.task.jobs.append(MetricJob(int(g.gt_index), np.array(h.T_cam_obj, dtype=np.float64),
                                               None if h0 is None else np.array(h0.T_cam_obj, dtype=np.float64),
                                               (c.estimator, int(g.gt_index), -1 if k is None else k)))
            instances.append(rec)
    # Estimates not matched to a GT instance (wrong object, or an instance that is no GT
    # part): the chosen pose of each such instance, for the BOP CSV.
    extra = [{"obj_id": int(lib[h.obj_id].obj_id), "score": float(h.score if vs is None else vs.score),
              "T_est": _pose_list(h.T_cam_obj)}
             for iid, hv in sorted(by_inst.items()) if iid not in matched
             for h, vs in hv[:1] if h.obj_id in lib]
    rec = _result(base, c, gts, t, instances=instances, extra=extra)
    rec["bop"] = _bop_pairs(instances, extra, gts, pending)
    return rec


def _bop_pairs(instances: list[dict], extra: list[dict], gts: list, pending: PendingFrame) -> dict:
    """What bop_toolkit's matching needs of one (frame, combination): the estimates of the
    BOP CSV (in its order: detected first samples, then the unmatched) with their scores, and
    their errors against every BOP target (visib_fract >= metrics.BOP_VISIB_MIN) of their
    object; the errors are queued on ``pending`` (``MetricJob.bop_only``) and land in each
    pair's ``errors``."""
    from ..metrics import BOP_VISIB_MIN

    ests = [(i["obj_id"], i["score"], i["T_est"]) for i in instances if i["detected"] and i.get("sample", 0) == 0]
    ests += [(x["obj_id"], x["score"], x["T_est"]) for x in extra]
    targets = [g for g in gts if (1.0 if g.visib_fract is None else g.visib_fract) >= BOP_VISIB_MIN]
    pairs = []
    for k, (oid, _, T) in enumerate(ests):
        for g in targets:
            if int(g.obj_id) == int(oid):
                pair = {"est": k, "gt_index": int(g.gt_index)}
                pairs.append(pair)
                pending.targets.append(pair)
                pending.task.jobs.append(MetricJob(int(g.gt_index), np.reshape(np.asarray(T, np.float64), (4, 4)),
                                                   None, ("", -1, -1), bop_only=True))
    return {"estimates": [{"obj_id": int(o), "score": float(sc)} for o, sc, _ in ests], "pairs": pairs}

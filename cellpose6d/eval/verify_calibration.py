"""Calibrate the depth verifier on held-out frames of one sensor (``verify.tolerances`` and
``verify.min_score`` of a pipeline config, :mod:`cellpose6d.verify.calibrate`).

On frames with ground-truth poses and masks (a BOP dataset recorded on the cell, or generated
frames of one sensor model), the pipeline's estimator and refiner produce their pose
hypotheses for every part from its GT mask (``--masks gt``) or for every segment of the
config's own segmenter (``--masks auto``: a learned segmenter's top-k classes per segment give
hypotheses of wrong classes too). Each hypothesis is labelled correct when its ADD(-S) error is
< 0.1 d (ADD-S for the library's ADD-S objects) and, as depth alone can judge it,
ADD-S-correct when its ADD-S error is < 0.1 d. With ``--masks auto`` the error is the smallest
against the GT parts of the hypothesis's class (a pose of a part that is not there, or of the
wrong class, is wrong); each hypothesis is also marked by what its segment is: ``pose`` (matched
one-to-one to a GT part of its class, IoU >= 0.5), ``class`` (matched to a part of another
class) or ``unmatched``. ``--choose`` runs the config's own choice as well (flip challenge,
verified fallback); its chosen pose per segment, and the flips and fallback poses it chose,
are among the hypotheses. Then:

1. ``sigma_1m`` of the verifier's z^2 noise term from the residuals at the GT poses
   (:func:`~cellpose6d.verify.calibrate.fit_sigma_1m`; the other tolerances are kept);
2. every hypothesis scored with those tolerances, and ``min_score`` = the smallest threshold
   accepting at most ``--max-fpr`` of the ADD-S-wrong hypotheses.

Writes ``verify.yaml`` (the ``verify`` section to put in the pipeline config),
``roc.png`` (ROC before / after, the two thresholds marked) and ``calibration.json``::

    python -m cellpose6d.eval.verify_calibration --data DATASET_DIR --out OUT_DIR [--max-fpr 0.01]
    python -m cellpose6d.eval.verify_calibration --synth 15 --sensor kinect --seed 6100 --out OUT_DIR
    python -m cellpose6d.eval.verify_calibration --synth 60 --look both --sensor mixed --seed 8100 \
        --config product --masks auto --choose --out OUT_DIR

``--config``: a pipeline config YAML or a named one (``product``, ``fast``, ``classical``): the
estimator and refiner whose hypotheses are scored, and with ``--masks auto`` its segmenter
(default: ``fpfh`` + ``icp-p2l``, the classical path, on GT masks). ``--look``: the generated
frames' look (``both``: the randomised look of seed S and the held-out look of seed S + 1,
alternating). The frames must not be the ones the estimator or segmenter was trained on.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from ..config import CollisionConfig, GraspConfig, PipelineConfig, StageConfig, VerifyTolerances
from ..data.bop import BopSample, gt_instances
from ..errors import InputError
from ..objects.model import ObjectLibrary
from ..types import Frame, Instance
from ..verify import calibrate as C
from ..verify.depth import DepthVerifier
from . import metrics as M

DEFAULT_MAX_FPR = 0.01
DEFAULT_MIN_SCORE = 0.75  # VerifyConfig's default, the "before" of the report


@dataclass
class FrameHypotheses:
    """One frame's GT instances and the refined pose hypotheses of them.

    ``instances``, ``gt_poses``, ``obj_ids``: the GT parts (GT masks; the residual fit uses
    them). ``inst_index`` (N,) int: which of ``segments`` (None: ``instances``) each hypothesis
    was made on; ``poses`` (N, 4, 4) T_cam_obj in m; ``err`` (N,) ADD(-S) and ``err_s`` (N,)
    ADD-S errors in m (inf: no GT part of its class); ``diam`` (N,) m. ``hyp_obj`` (N,) the
    hypotheses' objects (None: their instance's GT object); ``kind`` (N,) ``pose`` / ``class``
    / ``unmatched`` (module doc; None: all ``pose``); ``chosen`` (N,) bool, the pipeline's
    choice per segment (None: the best-scored hypothesis of each)."""

    frame: Frame
    instances: list[Instance]
    gt_poses: list[np.ndarray]
    obj_ids: list[int]
    scene_id: int = 0
    inst_index: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    poses: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    err: np.ndarray = field(default_factory=lambda: np.zeros(0))
    err_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    diam: np.ndarray = field(default_factory=lambda: np.zeros(0))
    hyp_obj: list | None = None
    segments: list[Instance] | None = None
    kind: np.ndarray | None = None
    chosen: np.ndarray | None = None

    def models(self) -> list:
        """The object (name or id) of each hypothesis."""
        return list(self.hyp_obj) if self.hyp_obj is not None else [self.obj_ids[k] for k in self.inst_index]

    def masks(self) -> list[np.ndarray]:
        """The mask (H, W) bool each hypothesis was made on."""
        segs = self.segments if self.segments is not None else self.instances
        return [segs[k].mask for k in self.inst_index]

    def kinds(self) -> np.ndarray:
        return self.kind if self.kind is not None else np.full(len(self.inst_index), "pose")


MASKS = ("gt", "auto")
KINDS = ("pose", "class", "unmatched")
SEGMENT_IOU = 0.5  # a segment is a GT part's when their masks overlap this much (one-to-one)


def hypothesis_pipeline(library: ObjectLibrary, config: PipelineConfig | None = None, masks: str = "gt",
                        choose: bool = False):
    """The Pipeline producing the hypotheses: ``config``'s estimator and refiner (default
    ``fpfh`` + ``icp-p2l``) on GT masks (``masks="auto"``: on the config's own segmenter's),
    one thread, collision and grasps off; without ``choose`` no flip challenge and no second
    opinion (the refined hypotheses alone)."""
    from ..pipeline import Pipeline

    if masks not in MASKS:
        raise InputError(f"masks must be one of {MASKS}, got {masks!r}")
    base = config or PipelineConfig.classical()
    upd: dict = dict(collision=CollisionConfig(enabled=False), grasps=GraspConfig(enabled=False), num_threads=1)
    if masks == "gt":
        upd["segmenter"] = StageConfig("gt")
    if not choose:
        upd.update(fallback_estimator=None, fallback_max_violation=None, flip_challenge=False)
    return Pipeline(library, None, base.replace(**upd))


def _errors(library: ObjectLibrary, name, T: np.ndarray, gts: list) -> tuple[float, float]:
    """(ADD(-S), ADD-S) m of pose ``T`` of object ``name``: the smallest against the GT parts
    ``gts`` (GTInstance) of that object; inf without one."""
    m = library[name]
    e = es = float("inf")
    for g in gts:
        if library[g.obj_id].name != m.name:
            continue
        G = g.T_cam_obj
        es_g = M.adds(T[:3, :3], T[:3, 3], G[:3, :3], G[:3, 3], m.points)
        e = min(e, es_g if m.adds_symmetric else M.add(T[:3, :3], T[:3, 3], G[:3, :3], G[:3, 3], m.points))
        es = min(es, es_g)
    return e, es


def label_hypotheses(library: ObjectLibrary, segments: list[Instance], hyps: list, gts: list
                     ) -> tuple[list[float], list[float], list[str]]:
    """(ADD(-S) (N,) m, ADD-S (N,) m, kind (N,)) of hypotheses ``hyps`` made on ``segments``
    against the GT parts ``gts`` (GTInstance, visible masks): the errors the smallest against
    the GT parts of each hypothesis's class (inf without one); kind ``pose`` / ``class`` /
    ``unmatched`` by the one-to-one matching of segments to GT parts (IoU >= SEGMENT_IOU)."""
    from .segmentation import greedy_match, mask_iou_matrix

    match = greedy_match(mask_iou_matrix([i.mask for i in segments], [g.mask_visib for g in gts]),
                         SEGMENT_IOU) if segments and gts else {}
    seg_gt = {segments[i].instance_id: j for j, i in match.items()}
    err, err_s, kind = [], [], []
    for h in hyps:
        e, es = _errors(library, h.obj_id, h.T_cam_obj, gts)
        j = seg_gt.get(h.instance_id)
        err.append(e), err_s.append(es)
        kind.append("unmatched" if j is None else
                    "pose" if library[gts[j].obj_id].name == library[h.obj_id].name else "class")
    return err, err_s, kind


def collect(samples: Iterable[BopSample], library: ObjectLibrary, pipe, min_visib: float = 0.3,
            masks: str = "gt", choose: bool = False) -> list[FrameHypotheses]:
    """The records of :func:`iter_records`, as a list."""
    return list(iter_records(samples, library, pipe, min_visib, masks, choose))


def iter_records(samples: Iterable[BopSample], library: ObjectLibrary, pipe, min_visib: float = 0.3,
                 masks: str = "gt", choose: bool = False) -> Iterator[FrameHypotheses]:
    """Every refined hypothesis of every GT instance (``visib_fract >= min_visib``) of
    ``samples``, or with ``masks="auto"`` of every segment of ``pipe``'s segmenter, with its
    ADD(-S) and ADD-S errors against the ground truth (module doc); one record per frame, as
    they come. ``choose``: the pipeline's choice per segment is run and marked (module doc)."""
    if masks not in MASKS:
        raise InputError(f"masks must be one of {MASKS}, got {masks!r}")
    for smp in samples:
        insts, gts = gt_instances(smp, library, min_visib)
        frame = smp.frame
        if masks == "gt":
            if not insts:
                continue
            seg = pipe.segment(frame, insts)
        else:
            seg = pipe.segment(frame)
            _, every_gt = gt_instances(smp, library, 0.0)  # a segment may be of any GT part
        hyps = pipe.refine(frame, seg, pipe.estimate(frame, seg)) if seg else []
        picked: set[int] = set()
        if choose and hyps:
            ch = pipe.verify_and_choose(frame, seg, hyps)
            have = {id(h) for h in hyps}
            hyps = hyps + [h for h, _ in ch if id(h) not in have]  # the flips / fallback poses it chose
            picked = {id(h) for h, _ in ch}
        pos = {inst.instance_id: k for k, inst in enumerate(seg)}
        rec = FrameHypotheses(frame.__class__(frame.depth, frame.intrinsics, None, frame.T_base_cam, frame.frame_id),
                              insts, [g.T_cam_obj for g in gts], [g.obj_id for g in gts], smp.scene_id)
        if masks == "gt":
            err, err_s, kind = [], [], []
            for h in hyps:
                k = pos[h.instance_id]
                m, G, T = library[rec.obj_ids[k]], rec.gt_poses[k], h.T_cam_obj
                err.append(M.add_or_adds(T[:3, :3], T[:3, 3], G[:3, :3], G[:3, 3], m.points, m.adds_symmetric))
                err_s.append(M.adds(T[:3, :3], T[:3, 3], G[:3, :3], G[:3, 3], m.points))
            kind = ["pose"] * len(hyps)
        else:
            err, err_s, kind = label_hypotheses(library, seg, hyps, every_gt)
        idx = [pos[h.instance_id] for h in hyps]
        poses = [h.T_cam_obj for h in hyps]
        diam = [library[h.obj_id].diameter for h in hyps]
        objs = [library[h.obj_id].name for h in hyps]
        rec.inst_index = np.asarray(idx, int)
        rec.poses = np.asarray(poses, np.float64).reshape(-1, 4, 4)
        rec.err, rec.err_s, rec.diam = (np.asarray(v, np.float64) for v in (err, err_s, diam))
        if masks == "auto":
            rec.hyp_obj, rec.segments, rec.kind = objs, seg, np.asarray(kind, dtype="<U9")
        if choose:
            rec.chosen = np.array([id(h) in picked for h in hyps], bool)
        yield rec


def save_records(records: list[FrameHypotheses], path: Path) -> Path:
    """``records`` (frames without RGB) as one gzip pickle at ``path``; :func:`load_records`."""
    import gzip
    import pickle

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with gzip.open(tmp, "wb", compresslevel=1) as f:
        pickle.dump(records, f, protocol=pickle.HIGHEST_PROTOCOL)
    tmp.replace(path)  # a killed run leaves no half-written chunk
    return path


def load_records(paths: Iterable[Path]) -> list[FrameHypotheses]:
    """The records of :func:`save_records` files (only files this tool wrote: they are pickles)."""
    import gzip
    import pickle

    out: list[FrameHypotheses] = []
    for p in paths:
        with gzip.open(p, "rb") as f:
            out += pickle.load(f)
    return out


def labels(records: list[FrameHypotheses]) -> tuple[np.ndarray, np.ndarray]:
    """(ADD(-S) correct (N,) bool, ADD-S correct (N,) bool) over all hypotheses, 0.1 d."""
    e = np.concatenate([r.err / r.diam for r in records]) if records else np.zeros(0)
    s = np.concatenate([r.err_s / r.diam for r in records]) if records else np.zeros(0)
    return e < 0.1, s < 0.1


def score_all(records: list[FrameHypotheses], library: ObjectLibrary, verifier: DepthVerifier
              ) -> tuple[np.ndarray, np.ndarray]:
    """(score (N,) of every hypothesis, chosen (N,) bool: the pipeline's choice where recorded,
    else the best-scored hypothesis of its instance, first on ties), in the order of :func:`labels`."""
    scores, chosen = [], []
    for r in records:
        depth = verifier.verification_depth(r.frame, r.instances)  # the depth the pipeline scores against
        s = np.array([verifier.score_pose(depth, r.frame.intrinsics, library[o], T, mk).score
                      for o, T, mk in zip(r.models(), r.poses, r.masks())])
        if r.chosen is not None:
            ch = r.chosen.copy()
        else:
            ch = np.zeros(len(s), bool)
            for k in np.unique(r.inst_index):
                j = np.flatnonzero(r.inst_index == k)
                ch[j[int(np.argmax(s[j]))]] = True
        scores.append(s), chosen.append(ch)
    if not scores:
        return np.zeros(0), np.zeros(0, bool)
    return np.concatenate(scores), np.concatenate(chosen)


def residuals(records: list[FrameHypotheses], library: ObjectLibrary, edge_px: int = 1
              ) -> tuple[np.ndarray, np.ndarray]:
    """(z (P,) m, observed - rendered depth (P,) m) over the instances' pixels at their GT poses."""
    zs, rs = [], []
    for r in records:
        for inst, T, oid in zip(r.instances, r.gt_poses, r.obj_ids):
            z, d = C.gt_residuals(r.frame.depth, r.frame.intrinsics, library[oid], T, inst.mask, edge_px)
            zs.append(z), rs.append(d)
    return np.concatenate(zs), np.concatenate(rs)


def _verifier(tol: VerifyTolerances) -> DepthVerifier:
    return DepthVerifier(**tol.model_dump())


def _num(x: float | None) -> float | None:
    return None if x is None or x != x else round(float(x), 4)  # JSON has no NaN: undefined is null


def _rates(scores: np.ndarray, correct: np.ndarray, t: float) -> dict:
    tpr, fpr = C.rates_at(scores, correct, t)
    return {"tpr": _num(tpr), "fpr": _num(fpr)}


def _bound(scores: np.ndarray, wrong: np.ndarray, t: float) -> dict:
    n, a = int(wrong.sum()), int((scores[wrong] >= t).sum())
    return {"wrong": n, "accepted": a, "fpr": _num(a / n) if n else None,
            "fpr_upper_95": _num(C.fpr_upper_bound(a, n)) if n else None}


def _summary(scores: np.ndarray, ok: np.ndarray, ok_s: np.ndarray, chosen: np.ndarray, t: float,
             kinds: np.ndarray | None = None) -> dict:
    """Rates of ``score >= t``: every hypothesis under ADD-S labels (with the FPR bound) and
    ADD(-S) labels, and the chosen hypothesis per instance under both; with ``kinds`` the
    wrong ones' counts per kind and the chosen poses' counts (``chosen_counts``: accepted =
    grasp-ready, of them wrong)."""
    n_wrong = int((~ok_s).sum())
    bound = C.fpr_upper_bound(int((scores[~ok_s] >= t).sum()), n_wrong) if n_wrong else None
    out = {"threshold": t, "adds": {**_rates(scores, ok_s, t), "fpr_upper_95": _num(bound)},
           "add(s)": _rates(scores, ok, t), "chosen_add(s)": _rates(scores[chosen], ok[chosen], t),
           "chosen_adds": _rates(scores[chosen], ok_s[chosen], t)}
    if kinds is not None:
        out["adds_wrong_by_kind"] = {k: _bound(scores, ~ok_s & (kinds == k), t) for k in KINDS}
        out["add(s)_wrong_by_kind"] = {k: _bound(scores, ~ok & (kinds == k), t) for k in KINDS}
        acc = chosen & (scores >= t)
        out["chosen_counts"] = {"chosen": int(chosen.sum()), "accepted": int(acc.sum()),
                                "accepted_adds_wrong": int((acc & ~ok_s).sum()),
                                "accepted_add(s)_wrong": int((acc & ~ok).sum()),
                                "accepted_class_or_unmatched": int((acc & (kinds != "pose")).sum()),
                                "chosen_adds_correct": int((chosen & ok_s).sum()),
                                "chosen_add(s)_correct": int((chosen & ok).sum())}
        out["chosen_adds_wrong"] = _bound(scores[chosen], ~ok_s[chosen], t)
        out["chosen_add(s)_wrong"] = _bound(scores[chosen], ~ok[chosen], t)
    return out


def kinds_of(records: list[FrameHypotheses]) -> np.ndarray:
    """(N,) the kind of every hypothesis (module doc), in the order of :func:`labels`."""
    return np.concatenate([r.kinds() for r in records]) if records else np.zeros(0, "<U9")


def evaluate(records: list[FrameHypotheses], library: ObjectLibrary, tolerances: VerifyTolerances,
             min_score: float, scored: tuple[np.ndarray, np.ndarray] | None = None,
             select: np.ndarray | None = None) -> dict:
    """TPR / FPR of ``min_score`` with ``tolerances`` on ``records`` (frames not calibrated on),
    the ROC AUCs; ``_curve`` holds (scores, ADD-S correct, min_score) for :func:`roc_png`.
    ``scored``: :func:`score_all`'s (scores, chosen) of these records with these tolerances,
    when already computed; ``select`` (N,) bool: only these hypotheses."""
    ok, ok_s = labels(records)
    s, ch = scored if scored is not None else score_all(records, library, _verifier(tolerances))
    kinds = kinds_of(records)
    e_s = np.concatenate([r.err_s / r.diam for r in records])
    if select is not None:
        ok, ok_s, s, ch, kinds, e_s = (v[select] for v in (ok, ok_s, s, ch, kinds, e_s))
    auc = lambda c: round(C.roc_auc(s, c), 4) if c.any() and not c.all() else None  # noqa: E731
    e_s = np.where(np.isfinite(e_s), e_s, np.nan)
    med = lambda sel: _num(np.nanmedian(e_s[sel])) if sel.any() else None  # noqa: E731
    acc = s >= min_score
    return {**_summary(s, ok, ok_s, ch, min_score, kinds), "auc_adds": auc(ok_s), "auc_add(s)": auc(ok),
            # how far off (ADD-S / d) the ADD-S-correct hypotheses are that the threshold accepts / rejects
            "adds_d_median_correct": {"accepted": med(ok_s & acc), "rejected": med(ok_s & ~acc)},
            "hypotheses": int(len(ok)), "adds_wrong": int((~ok_s).sum()), "_curve": (s, ok_s, min_score)}


def calibrate(records: list[FrameHypotheses], library: ObjectLibrary, max_fpr: float = DEFAULT_MAX_FPR,
              base: VerifyTolerances | None = None, fit_noise: bool = True, quantile: float = 0.9,
              default_min_score: float = DEFAULT_MIN_SCORE) -> dict:
    """Fit the tolerances (``fit_noise``: ``sigma_1m`` from GT residuals, else ``base``) and the
    threshold; ROC and rates before (``base`` tolerances at ``default_min_score``) and after.
    Returns a JSON-able dict; ``_curves`` holds the arrays for :func:`roc_png`."""
    base = base or VerifyTolerances()
    if not records:
        raise InputError("no frames with GT instances to calibrate on")
    ok, ok_s = labels(records)
    kinds = kinds_of(records)
    tol = base
    fitted = None
    if fit_noise:
        z, d = residuals(records, library, DepthVerifier().edge_px)
        fitted = C.fit_sigma_1m(z, d, base.noise_k, quantile)
        tol = base.model_copy(update={"sigma_1m": round(max(fitted, base.sigma_1m), 6)})
    s0, ch0 = score_all(records, library, _verifier(base))
    s1, ch1 = score_all(records, library, _verifier(tol)) if tol != base else (s0, ch0)
    t = C.threshold_at_fpr(s1, ok_s, max_fpr)
    t_base = C.threshold_at_fpr(s0, ok_s, max_fpr)
    t_bound, held = C.threshold_at_fpr_bound(s0, ok_s, max_fpr) if max_fpr > 0 else (t_base, False)
    auc = lambda s, c: round(C.roc_auc(s, c), 4) if c.any() and not c.all() else None  # noqa: E731
    return {"frames": len(records), "instances": int(sum(len(r.instances) for r in records)),
            "hypotheses": int(len(ok)), "add(s)_correct": int(ok.sum()), "adds_wrong": int((~ok_s).sum()),
            "max_fpr": max_fpr, "noise_quantile": quantile if fit_noise else None,
            "sigma_1m_fitted": fitted, "tolerances_before": base.model_dump(), "tolerances": tol.model_dump(),
            "auc_adds": {"before": auc(s0, ok_s), "after": auc(s1, ok_s)},
            "auc_add(s)": {"before": auc(s0, ok), "after": auc(s1, ok)},
            "min_score": t, "min_score_base_tolerances": t_base,
            # base tolerances, the threshold keeping the 95 % bound (not just the rate) <= max_fpr
            "min_score_bound_base_tolerances": t_bound, "bound_held": held,
            "wrong_needed": C.wrong_needed(max_fpr) if max_fpr > 0 else None,
            "before": _summary(s0, ok, ok_s, ch0, default_min_score, kinds),
            "threshold_only": _summary(s0, ok, ok_s, ch0, t_base, kinds),
            "threshold_bound": _summary(s0, ok, ok_s, ch0, t_bound, kinds),
            "after": _summary(s1, ok, ok_s, ch1, t, kinds),
            "_curves": {"before": (s0, ok_s, default_min_score), "after": (s1, ok_s, t)},
            "_scored": {"before": (s0, ch0), "after": (s1, ch1)}}


def plot_roc(ax, curves: dict[str, tuple[np.ndarray, np.ndarray, float]], lw: float = 1.5, ms: float = 6,
             annotate: bool = True) -> None:
    """Onto matplotlib axes ``ax``: the ROC of each ``label: (scores, correct, threshold)`` (an
    entry without both classes is left out) with its threshold marked, FPR on a symlog axis."""
    for (lbl, (s, c, t)), col in zip(curves.items(), ("tab:grey", "tab:blue", "tab:orange", "tab:green")):
        if c.all() or not c.any():
            continue
        _, tpr, fpr = C.roc_curve(s, c)
        ax.plot(fpr, tpr, color=col, lw=lw, label=f"{lbl} (AUC {C.roc_auc(s, c):.3f})")
        tp, fp = C.rates_at(s, c, t)
        ax.plot([fp], [tp], "o", color=col, ms=ms)
        if annotate:
            ax.annotate(f"{t:.3f}", (fp, tp), textcoords="offset points", xytext=(6, -10), fontsize=7, color=col)
    ax.set_xscale("symlog", linthresh=0.01)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)


def roc_png(curves: dict[str, tuple[np.ndarray, np.ndarray, float]], path: Path, title: str) -> Path:
    """ROC (ADD-S labels) per entry ``label: (scores, correct, threshold)``, the threshold marked."""
    from .plots import _plt, _save

    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.6, 4.2))
    plot_roc(ax, curves)
    ax.set_xlabel("FPR: ADD-S-wrong hypotheses accepted (symlog)")
    ax.set_ylabel("TPR: ADD-S-correct hypotheses accepted")
    ax.set_title(title, fontsize=8)
    ax.legend(fontsize=7, loc="lower right")
    return Path(_save(fig, Path(path)))


def write_outputs(res: dict, out: Path, source: str) -> None:
    """``verify.yaml``, ``roc.png`` and ``calibration.json`` of one calibration in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    a = res["after"]
    note = (f"Depth-verifier calibration on {source}: {res['frames']} frames, {res['hypotheses']} hypotheses,\n"
            f"{res['adds_wrong']} of them ADD-S-wrong; min_score accepts <= {res['max_fpr']:g} of those "
            f"(measured FPR {a['adds']['fpr']}, TPR {a['adds']['tpr']};\n"
            f"95 % upper bound on the FPR from {res['adds_wrong']} wrong hypotheses: {a['adds']['fpr_upper_95']}).")
    if "min_score_bound_base_tolerances" in res:
        note += (f"\nWith the base tolerances, the threshold keeping that bound <= {res['max_fpr']:g}: "
                 f"{res['min_score_bound_base_tolerances']:.3f}"
                 f"{'' if res['bound_held'] else ' (not held: above every wrong score, too few of them)'}.")
    bound = a["adds"]["fpr_upper_95"]
    if bound is not None and bound > res["max_fpr"]:
        need = f"about {res['wrong_needed']} are needed" if res["wrong_needed"] else "no number bounds a rate of 0"
        note += (f"\nWARNING: too few wrong hypotheses to hold FPR <= {res['max_fpr']:g}: {need};\n"
                 "calibrate on more frames before relying on this min_score.")
    (out / "verify.yaml").write_text(C.snippet(res["min_score"], res["tolerances"], note))
    c = res["_curves"]
    roc_png({f"before: default tolerances, {c['before'][2]:.2f}": c["before"],
             f"after: calibrated, {c['after'][2]:.3f}": c["after"]}, out / "roc.png",
            f"verification ROC, {source}")
    (out / "calibration.json").write_text(json.dumps({k: v for k, v in res.items() if not k.startswith("_")},
                                                     indent=1))


LOOKS = ("default", "randomised", "heldout", "both")


def look_config(look: str, sensor: str):
    """The SynthConfig of a generated look (:func:`cellpose6d.data.synth.config.look_config`:
    ``default``, ``randomised`` or ``heldout``) with depth sensor ``sensor``."""
    import dataclasses

    from ..data.synth.config import look_config as named_look

    if look not in LOOKS[:3]:
        raise InputError(f"look must be one of {LOOKS[:3]} here, got {look!r}")
    return dataclasses.replace(named_look(look), sensor=sensor).validate()


def synth_frames(library: ObjectLibrary, n: int, seed: int, look: str, sensor: str) -> Iterator[BopSample]:
    """``n`` generated frames of ``look`` (:data:`LOOKS`); ``both``: the randomised look of
    ``seed`` and the held-out look of ``seed + 1``, alternating (randomised first)."""
    from ..data.synth.generator import iter_synth_frames

    if look != "both":
        yield from iter_synth_frames(library, n, seed=seed, config=look_config(look, sensor))
        return
    a = iter_synth_frames(library, (n + 1) // 2, seed=seed, config=look_config("randomised", sensor))
    b = iter_synth_frames(library, n // 2, seed=seed + 1, config=look_config("heldout", sensor))
    for i in range(n):
        yield next(a if i % 2 == 0 else b)


def pipeline_config(spec: str | Path | None) -> PipelineConfig | None:
    """A named config (``product``, ``fast``, ``classical``), a YAML file's, or None."""
    if spec is None:
        return None
    if str(spec) in ("product", "fast", "classical"):
        return PipelineConfig.named(str(spec))
    return PipelineConfig.from_yaml(spec)


def _samples(a: argparse.Namespace) -> tuple[ObjectLibrary, Iterable[BopSample], str]:
    from ..objects.library import load_library

    if a.synth:
        lib = load_library(a.objects, with_grasps=False)
        return lib, synth_frames(lib, a.synth, a.seed, a.look, a.sensor), \
            f"generated frames, {a.look} look, sensor {a.sensor}, seed {a.seed}"
    if a.data is None:
        raise InputError("give --data DATASET_DIR (BOP format with models/) or --synth N")
    from ..data.bop import BopDataset

    lib = load_library(str(a.data / "models"), with_grasps=False)
    ds = BopDataset(a.data, a.split, load_rgb=False)
    n = len(ds) if not a.max_frames else min(a.max_frames, len(ds))
    return lib, (ds[i] for i in range(n)), f"{a.data.name} ({a.split or 'first split'})"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=None, help="BOP dataset dir with models/ (frames with GT poses)")
    ap.add_argument("--split", default=None, help="BOP split dir inside --data (default: the first present)")
    ap.add_argument("--max-frames", type=int, default=0, help="0 = all")
    ap.add_argument("--synth", type=int, default=0, help="N generated frames instead of --data")
    ap.add_argument("--sensor", default="kinect", help="--synth sensor model (basic, kinect, stereo, tof, mixed)")
    ap.add_argument("--look", default="default", choices=LOOKS, help="--synth look (module doc)")
    ap.add_argument("--seed", type=int, default=6100, help="--synth seed (never one trained on)")
    ap.add_argument("--objects", default="builtin", help="--synth object library")
    ap.add_argument("--config", default=None, help="pipeline config YAML or product / fast / classical")
    ap.add_argument("--masks", default="gt", choices=MASKS, help="GT masks, or the config's segmenter's")
    ap.add_argument("--choose", action="store_true", help="run the config's choice too (flips, second opinion)")
    ap.add_argument("--min-visib", type=float, default=0.3)
    ap.add_argument("--max-fpr", type=float, default=DEFAULT_MAX_FPR)
    ap.add_argument("--no-fit-noise", action="store_true", help="keep the tolerances, calibrate min_score only")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    lib, samples, source = _samples(a)
    cfg = pipeline_config(a.config)
    base = cfg.verify.tolerances if cfg is not None else VerifyTolerances()
    c0, w0 = time.process_time(), time.perf_counter()
    recs = collect(samples, lib, hypothesis_pipeline(lib, cfg, a.masks, a.choose), a.min_visib, a.masks, a.choose)
    res = calibrate(recs, lib, a.max_fpr, base, not a.no_fit_noise)
    res["command"] = "python -m cellpose6d.eval.verify_calibration " + " ".join(sys.argv[1:] if argv is None else argv)
    res["source"], res["cpu_s"], res["wall_s"] = source, time.process_time() - c0, time.perf_counter() - w0
    write_outputs(res, a.out, source)
    print((a.out / "verify.yaml").read_text())  # with the WARNING line where the frames are too few
    for k in ("before", "threshold_only", "threshold_bound", "after"):
        r = res[k]
        print(f"{k:<15} min_score {r['threshold']:.3f}  ADD-S TPR {r['adds']['tpr']} FPR {r['adds']['fpr']}  "
              f"ADD(-S) TPR {r['add(s)']['tpr']} FPR {r['add(s)']['fpr']}")
    print(f"wrote {a.out}/verify.yaml, roc.png, calibration.json "
          f"({res['cpu_s']:.0f} s CPU, {res['wall_s']:.0f} s wall)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

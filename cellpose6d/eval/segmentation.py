"""Instance-segmentation metrics: predicted :class:`Instance` masks against ground-truth masks.

Matching: a prediction and a ground-truth part match when their mask IoU is >= ``iou_thr``
(0.5; at that threshold a mask can match at most one other, so the greedy highest-IoU-first
matching is the optimal one). Parts less visible than ``min_visib`` (0.3) are not required:
missing them costs no recall, and a prediction matching one (IoU >= ``iou_thr``) is neither a
true nor a false positive.

Per frame and summed over frames:
- recall = matched required parts / required parts,
- precision = matched predictions / (predictions - those matching unrequired parts),
- class accuracy = matched predictions whose top class (``obj_ids[0]``) is the part's / matched,
- mean IoU = mean over required parts of the best IoU of any prediction (0 when none),
- segmentation ms per frame (given by the caller),
- detection average precision, COCO / BOP style (:func:`average_precision`): per class, the
  predictions of all frames ranked by confidence (``Instance.score`` times the top class's
  probability), each a true positive when it takes a not yet taken part of its class with
  mask IoU >= t; AP is the 101-point interpolated area under precision-recall, ``ap50`` at
  t = 0.5 and ``ap`` the mean over t = 0.50, 0.55, ..., 0.95 and the classes with required
  parts; ``ap50_agnostic`` ranks all predictions as one class (the masks alone).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ..errors import InputError
from ..types import Instance


@dataclass
class GTMask:
    """A ground-truth part: visible mask (H, W) bool, object name, visible fraction in [0, 1]."""

    mask: np.ndarray
    obj_name: str
    visib_fract: float = 1.0


@dataclass
class SegCounts:
    """Counts (summed over frames) behind the figures; ``ious`` = best IoU per required part."""

    n_required: int = 0
    n_matched_required: int = 0
    n_pred: int = 0
    n_pred_ignored: int = 0
    n_pred_matched: int = 0
    n_class_correct: int = 0
    ious: list[float] = field(default_factory=list)
    ms: list[float] = field(default_factory=list)
    per_object: dict[str, list[int]] = field(default_factory=dict)  # name -> [required, matched, class correct]
    # detection AP: per prediction (class, confidence, outcome per AP_IOUS threshold: 1 true
    # positive, 0 false positive, -1 ignored), by class and class-agnostic; required parts per class
    dets: list[list] = field(default_factory=list)
    dets_agnostic: list[list] = field(default_factory=list)
    n_required_class: dict[str, int] = field(default_factory=dict)

    def add(self, other: "SegCounts") -> None:
        self.n_required += other.n_required
        self.n_matched_required += other.n_matched_required
        self.n_pred += other.n_pred
        self.n_pred_ignored += other.n_pred_ignored
        self.n_pred_matched += other.n_pred_matched
        self.n_class_correct += other.n_class_correct
        self.ious += other.ious
        self.ms += other.ms
        for k, v in other.per_object.items():
            acc = self.per_object.setdefault(k, [0, 0, 0])
            for i in range(3):
                acc[i] += v[i]
        self.dets += other.dets
        self.dets_agnostic += other.dets_agnostic
        for k, v in other.n_required_class.items():
            self.n_required_class[k] = self.n_required_class.get(k, 0) + v

    def summary(self) -> dict[str, float]:
        """recall, precision, class_accuracy, mean_iou, ap, ap50, ap50_agnostic (NaN when
        undefined), ms median and p95, counts."""
        nan = float("nan")
        denom_p = self.n_pred - self.n_pred_ignored
        ms = np.asarray(self.ms, float)
        return {
            "recall": self.n_matched_required / self.n_required if self.n_required else nan,
            "precision": self.n_pred_matched / denom_p if denom_p > 0 else nan,
            "class_accuracy": self.n_class_correct / self.n_pred_matched if self.n_pred_matched else nan,
            "mean_iou": float(np.mean(self.ious)) if self.ious else nan,
            **self.ap(),
            "ms_median": float(np.median(ms)) if ms.size else nan,
            "ms_p95": float(np.percentile(ms, 95)) if ms.size else nan,
            "n_required": self.n_required, "n_matched": self.n_matched_required,
            "n_pred": self.n_pred, "n_pred_ignored": self.n_pred_ignored,
        }


    def ap(self) -> dict[str, float]:
        """{"ap", "ap50", "ap50_agnostic"} over the frames added (NaN without required parts)."""
        nan = float("nan")
        classes = [c for c, n in self.n_required_class.items() if n > 0]
        if not classes:
            return {"ap": nan, "ap50": nan, "ap50_agnostic": nan}
        table = np.array([[average_precision([d[1] for d in self.dets if d[0] == c],
                                             [d[2][t] for d in self.dets if d[0] == c], self.n_required_class[c])
                           for t in range(len(AP_IOUS))] for c in classes])
        agn = average_precision([d[1] for d in self.dets_agnostic], [d[2][0] for d in self.dets_agnostic],
                                sum(self.n_required_class[c] for c in classes))
        return {"ap": float(table.mean()), "ap50": float(table[:, 0].mean()), "ap50_agnostic": agn}


AP_IOUS = tuple(round(0.5 + 0.05 * i, 2) for i in range(10))   # COCO / BOP mask IoU thresholds


def average_precision(conf: Sequence[float], outcome: Sequence[int], n_gt: int) -> float:
    """101-point interpolated average precision of detections with confidences ``conf`` and
    ``outcome`` 1 (true positive), 0 (false positive) or -1 (ignored: it matched a part not
    required), against ``n_gt`` required parts (COCO's definition: the precision envelope
    max_{r' >= r} p(r') averaged at recall r = 0, 0.01, ..., 1; 0 where r is not reached).
    Equal confidences keep the given order.

    >>> round(average_precision([0.9, 0.8, 0.7], [1, 0, 1], 2), 4)   # p = 1 to r = 0.5, then 2/3
    0.835
    >>> average_precision([], [], 3), average_precision([0.5], [1], 1)
    (0.0, 1.0)
    """
    if n_gt <= 0:
        raise InputError(f"average_precision needs n_gt >= 1 required parts, got {n_gt}")
    c, o = np.asarray(conf, float), np.asarray(outcome, int)
    if c.shape != o.shape:
        raise InputError(f"conf and outcome must have one length, got {c.shape} and {o.shape}")
    keep = o >= 0
    c, o = c[keep], o[keep]
    if o.size == 0:
        return 0.0
    o = o[np.argsort(-c, kind="stable")]
    tp = np.cumsum(o)
    recall = tp / n_gt
    precision = tp / np.arange(1, o.size + 1)
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    r = np.linspace(0.0, 1.0, 101)
    at = np.searchsorted(recall, r - 1e-12, side="left")   # first rank reaching each recall
    return float(np.where(at < o.size, envelope[np.minimum(at, o.size - 1)], 0.0).mean())


def _ap_outcomes(iou: np.ndarray, order: np.ndarray, required: np.ndarray, allowed: np.ndarray) -> list[list[int]]:
    """Per prediction (rows of ``iou`` (P, G)), its outcome at each AP_IOUS threshold: visited
    in ``order`` (confidence, best first), each takes the untaken allowed part of highest IoU
    >= t, preferring required parts (COCO: a match to a part not required is ignored, -1);
    ``allowed`` (P, G) bool: the parts a prediction may take (its class)."""
    P, G = iou.shape
    out = [[0] * len(AP_IOUS) for _ in range(P)]
    for t, thr in enumerate(AP_IOUS):
        taken = np.zeros(G, bool)
        for i in order:
            ok = allowed[i] & ~taken & (iou[i] >= thr)
            if not ok.any():
                continue
            cand = ok & required if (ok & required).any() else ok
            j = int(np.argmax(np.where(cand, iou[i], -1.0)))
            taken[j] = True
            out[i][t] = 1 if required[j] else -1
    return out


def mask_iou_matrix(pred: Sequence[np.ndarray], gt: Sequence[np.ndarray]) -> np.ndarray:
    """(P, G) IoU of every predicted and ground-truth (H, W) bool mask (0 where both are empty)."""
    if not pred or not gt:
        return np.zeros((len(pred), len(gt)))
    shape = gt[0].shape
    for m in list(pred) + list(gt):
        if m.shape != shape:
            raise InputError(f"masks must all have one shape; got {m.shape} and {shape}")
    P = np.stack([m.reshape(-1) for m in pred]).astype(np.float32)
    G = np.stack([m.reshape(-1) for m in gt]).astype(np.float32)
    inter = P @ G.T
    union = P.sum(1)[:, None] + G.sum(1)[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1), 0.0)


def greedy_match(iou: np.ndarray, iou_thr: float) -> dict[int, int]:
    """One-to-one matches {gt index j: prediction index i} of an IoU matrix (n_pred, n_gt):
    pairs with IoU >= ``iou_thr`` taken greedily by descending IoU (ties: lower i, then j)."""
    pairs = sorted(((iou[i, j], i, j) for i in range(iou.shape[0]) for j in range(iou.shape[1])
                    if iou[i, j] >= iou_thr), key=lambda t: (-t[0], t[1], t[2]))
    used_p, used_g, match = set(), set(), {}
    for _, i, j in pairs:
        if i not in used_p and j not in used_g:
            used_p.add(i); used_g.add(j); match[j] = i
    return match


def match_frame(pred: Sequence[Instance], gt: Sequence[GTMask], iou_thr: float = 0.5, min_visib: float = 0.3,
                ms: float | None = None) -> SegCounts:
    """Counts of one frame (see the module docstring)."""
    if not 0 < iou_thr <= 1:
        raise InputError(f"iou_thr must be in (0, 1], got {iou_thr}")
    iou = mask_iou_matrix([p.mask for p in pred], [g.mask for g in gt])
    match = greedy_match(iou, iou_thr)
    c = SegCounts(n_pred=len(pred))
    if ms is not None:
        c.ms.append(float(ms))
    for j, g in enumerate(gt):
        required = g.visib_fract >= min_visib
        i = match.get(j)
        if not required:
            if i is not None:
                c.n_pred_ignored += 1
            continue
        rec = c.per_object.setdefault(g.obj_name, [0, 0, 0])
        c.n_required += 1
        rec[0] += 1
        c.ious.append(float(iou[:, j].max()) if len(pred) else 0.0)
        if i is not None:
            c.n_matched_required += 1
            c.n_pred_matched += 1
            rec[1] += 1
            if pred[i].obj_ids and pred[i].obj_ids[0] == g.obj_name:
                c.n_class_correct += 1
                rec[2] += 1
        c.n_required_class[g.obj_name] = c.n_required_class.get(g.obj_name, 0) + 1
    # detection AP: each prediction as its top class with its confidence
    conf = np.array([float(p.score) * (float(p.obj_probs[0]) if p.obj_probs else 1.0) for p in pred])
    order = np.argsort(-conf, kind="stable")
    required = np.array([g.visib_fract >= min_visib for g in gt], bool)
    cls = [p.obj_ids[0] if p.obj_ids else None for p in pred]
    same = np.array([[k is not None and k == g.obj_name for g in gt] for k in cls], bool).reshape(len(pred), len(gt))
    for i, o in enumerate(_ap_outcomes(iou, order, required, same)):
        if cls[i] is not None:
            c.dets.append([cls[i], float(conf[i]), o])
    for i, o in enumerate(_ap_outcomes(iou, order, required, np.ones_like(same))):
        c.dets_agnostic.append(["", float(conf[i]), o[:1]])
    return c

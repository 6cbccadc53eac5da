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
- segmentation ms per frame (given by the caller).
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

    def summary(self) -> dict[str, float]:
        """recall, precision, class_accuracy, mean_iou (NaN when undefined), ms median and p95, counts."""
        nan = float("nan")
        denom_p = self.n_pred - self.n_pred_ignored
        ms = np.asarray(self.ms, float)
        return {
            "recall": self.n_matched_required / self.n_required if self.n_required else nan,
            "precision": self.n_pred_matched / denom_p if denom_p > 0 else nan,
            "class_accuracy": self.n_class_correct / self.n_pred_matched if self.n_pred_matched else nan,
            "mean_iou": float(np.mean(self.ious)) if self.ious else nan,
            "ms_median": float(np.median(ms)) if ms.size else nan,
            "ms_p95": float(np.percentile(ms, 95)) if ms.size else nan,
            "n_required": self.n_required, "n_matched": self.n_matched_required,
            "n_pred": self.n_pred, "n_pred_ignored": self.n_pred_ignored,
        }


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
    return c

"""Calibrating the depth verifier for one depth sensor: its noise tolerance and its threshold.

Two steps, both from held-out frames of that sensor with ground-truth poses:

1. **Noise tolerance** (:func:`gt_residuals`, :func:`fit_sigma_1m`): the verifier's tolerance
   grows as ``noise_k * sigma_1m * z**2`` (``verify/depth.py``). ``sigma_1m`` is set so that
   this term covers the ``quantile`` of ``|D - R| / z**2`` over the instances' pixels at the
   ground-truth poses (observed depth ``D`` against the model rendered at the GT pose ``R``):
   what the sensor (and the ground truth's own error) puts between a right pose and its
   measurement.
2. **Threshold** (:func:`roc_curve`, :func:`threshold_at_fpr`): the ROC of the verification
   score over pose hypotheses labelled correct / wrong, and the smallest ``min_score`` that
   accepts at most ``max_fpr`` of the wrong ones.

Pure functions of arrays; the driver that runs the pipeline on frames and labels its
hypotheses is :mod:`cellpose6d.eval.verify_calibration`.
"""
from __future__ import annotations

import math

import numpy as np
import yaml

from ..errors import InputError
from ..objects.model import ObjectModel
from ..render.model_crop import render_model_crop
from ..types import CameraIntrinsics
from .depth import _erode


def _scores_labels(scores, correct) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    c = np.asarray(correct, dtype=bool).reshape(-1)
    if s.shape != c.shape:
        raise InputError(f"expected one label per score, got {s.size} scores and {c.size} labels")
    if not np.all(np.isfinite(s)):
        raise InputError("verification scores must be finite")
    return s, c


def rates_at(scores, correct, threshold: float) -> tuple[float, float]:
    """(TPR, FPR) of accepting ``score >= threshold``: the fraction of the correct (True) and of
    the wrong (False) hypotheses accepted; NaN where a class is empty. ``scores`` (N,) in [0, 1],
    ``correct`` (N,) bool."""
    s, c = _scores_labels(scores, correct)
    acc = s >= threshold
    tpr = float(acc[c].mean()) if c.any() else float("nan")
    fpr = float(acc[~c].mean()) if (~c).any() else float("nan")
    return tpr, fpr


def roc_curve(scores, correct) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(thresholds (M,), TPR (M,), FPR (M,)) of ``score >= threshold`` for every distinct score,
    highest first, preceded by +inf (nothing accepted: TPR = FPR = 0). Needs both classes."""
    s, c = _scores_labels(scores, correct)
    if not c.any() or c.all():
        raise InputError(f"an ROC needs correct and wrong hypotheses, got {int(c.sum())} correct, "
                         f"{int((~c).sum())} wrong")
    ts = np.concatenate([[np.inf], np.unique(s)[::-1]])
    acc = s[None, :] >= ts[:, None]
    return ts, acc[:, c].mean(axis=1), acc[:, ~c].mean(axis=1)


def roc_auc(scores, correct) -> float:
    """Probability that a correct hypothesis outscores a wrong one (ties count half)."""
    s, c = _scores_labels(scores, correct)
    pos, neg = s[c], s[~c]
    if len(pos) == 0 or len(neg) == 0:
        raise InputError("an ROC AUC needs correct and wrong hypotheses")
    return float((pos[:, None] > neg[None, :]).mean() + 0.5 * (pos[:, None] == neg[None, :]).mean())


def _wrong_scores(scores, correct) -> np.ndarray:
    """The wrong hypotheses' scores, highest first; InputError when there are none."""
    s, c = _scores_labels(scores, correct)
    neg = np.sort(s[~c])[::-1]
    if len(neg) == 0:
        raise InputError("no wrong hypotheses: the false-positive rate cannot be measured")
    return neg


def threshold_at_fpr(scores, correct, max_fpr: float, decimals: int = 3) -> float:
    """The smallest threshold, on a grid of ``10**-decimals``, whose ``score >= threshold``
    accepts at most ``max_fpr`` (0..1) of the wrong hypotheses: just above the
    ``floor(max_fpr * n_wrong) + 1``-th highest wrong score (0 when that many wrong ones do not
    exist). Raises InputError without wrong hypotheses (nothing to calibrate against) or when
    no threshold <= 1 is high enough."""
    if not 0.0 <= max_fpr < 1.0:
        raise InputError(f"max_fpr must be in [0, 1), got {max_fpr}")
    neg = _wrong_scores(scores, correct)
    k = int(math.floor(max_fpr * len(neg) + 1e-9))  # wrong ones that may be accepted
    return _threshold_above(neg, k, max_fpr, decimals)


def _threshold_above(neg: np.ndarray, k: int, max_fpr: float, decimals: int) -> float:
    """The grid point just above the (k+1)-th highest of the wrong scores ``neg`` (sorted,
    highest first): at most k of them accepted; 0 when there are no more than k."""
    if k >= len(neg):
        return 0.0
    step = 10.0 ** -decimals
    t = round((math.floor(neg[k] / step) + 1) * step, decimals)  # the grid point just above neg[k]
    if t <= neg[k]:  # floating point put neg[k] / step just below a whole number
        t = round(t + step, decimals)
    if t > 1.0:
        raise InputError(f"{k + 1} wrong hypotheses score {neg[k]:.3f} or more: no threshold <= 1 accepts at "
                         f"most {max_fpr:g} of the {len(neg)} wrong ones")
    return float(t)


def threshold_at_fpr_bound(scores, correct, max_fpr: float, confidence: float = 0.95,
                           decimals: int = 3) -> tuple[float, bool]:
    """(threshold, held): the smallest threshold (grid ``10**-decimals``) whose accepted wrong
    hypotheses, k of n, keep the one-sided Clopper-Pearson bound (:func:`fpr_upper_bound`) at
    ``confidence`` <= ``max_fpr``: the rate then holds beyond these frames with that
    confidence, not just on them. With too few wrong hypotheses for any k (n <
    :func:`wrong_needed`) it is the threshold above every wrong score and ``held`` is False."""
    if not 0.0 < max_fpr < 1.0:
        raise InputError(f"max_fpr must be in (0, 1), got {max_fpr}")
    neg = _wrong_scores(scores, correct)
    k = int(math.floor(max_fpr * len(neg) + 1e-9))
    while k > 0 and fpr_upper_bound(k, len(neg), confidence) > max_fpr:
        k -= 1
    held = fpr_upper_bound(k, len(neg), confidence) <= max_fpr
    return _threshold_above(neg, k, max_fpr, decimals), held


def fpr_upper_bound(n_accepted: int, n_wrong: int, confidence: float = 0.95) -> float:
    """One-sided Clopper-Pearson upper bound on the false-positive rate when ``n_accepted`` of
    ``n_wrong`` wrong hypotheses were accepted: with none accepted of n it is
    ``1 - (1 - confidence)**(1 / n)`` (300 wrong hypotheses bound it by 1 % at 95 %)."""
    from scipy.stats import beta

    if n_wrong <= 0 or not 0 <= n_accepted <= n_wrong:
        raise InputError(f"expected 0 <= n_accepted <= n_wrong, n_wrong > 0; got {n_accepted}, {n_wrong}")
    if n_accepted == n_wrong:
        return 1.0
    return float(beta.ppf(confidence, n_accepted + 1, n_wrong - n_accepted))


def wrong_needed(max_fpr: float, confidence: float = 0.95) -> int:
    """The fewest wrong hypotheses that, none accepted, bound the false-positive rate by
    ``max_fpr`` (0..1) at ``confidence`` (:func:`fpr_upper_bound`): 299 for 1 % at 95 %."""
    if not 0.0 < max_fpr < 1.0 or not 0.0 < confidence < 1.0:
        raise InputError(f"max_fpr and confidence must be in (0, 1), got {max_fpr}, {confidence}")
    return int(math.ceil(math.log(1.0 - confidence) / math.log(1.0 - max_fpr) - 1e-9))


def gt_residuals(depth: np.ndarray, K: CameraIntrinsics, model: ObjectModel, T_cam_obj: np.ndarray,
                 mask: np.ndarray, edge_px: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(z (N,) m, D - R (N,) m) over the pixels of ``mask`` (H, W) bool, eroded by ``edge_px``,
    where both the observed ``depth`` (H, W) float32 m and the model rendered at ``T_cam_obj``
    (4x4, m) have depth; z is the rendered depth. Empty arrays when the model is out of view."""
    if depth.shape != mask.shape:
        raise InputError(f"depth is {depth.shape}, mask is {mask.shape}")
    r = render_model_crop(model.mesh, T_cam_obj, K)
    if r is None:
        return np.zeros(0), np.zeros(0)
    R, (u0, v0, u1, v1) = r
    D = depth[v0:v1, u0:u1].astype(np.float64)
    M = _erode(mask[v0:v1, u0:u1], edge_px) & (R > 0) & (D > 0)
    z = R[M].astype(np.float64)
    return z, D[M] - z


def fit_sigma_1m(z, residual, noise_k: float = 3.0, quantile: float = 0.9) -> float:
    """``sigma_1m`` (m) such that ``noise_k * sigma_1m * z**2`` covers the ``quantile`` of the
    pixels' ``|residual| / z**2``; ``z``, ``residual`` (N,) m."""
    z = np.asarray(z, dtype=np.float64).reshape(-1)
    r = np.asarray(residual, dtype=np.float64).reshape(-1)
    if z.shape != r.shape or z.size == 0:
        raise InputError(f"expected equal non-empty z and residual arrays, got {z.size} and {r.size}")
    if np.any(z <= 0) or noise_k <= 0 or not 0.0 < quantile < 1.0:
        raise InputError("z must be > 0 m, noise_k > 0 and quantile in (0, 1)")
    return float(np.quantile(np.abs(r) / z ** 2, quantile) / noise_k)


def snippet(min_score: float, tolerances: dict[str, float], comment: str = "") -> str:
    """The YAML text of a pipeline config's ``verify`` section with this threshold and these
    tolerances (``VerifyTolerances`` fields, metres), ``comment`` lines first (``# ``)."""
    head = "".join(f"# {ln}\n" for ln in comment.splitlines())
    body = {"verify": {"min_score": float(min_score),
                       "tolerances": {k: float(round(v, 6)) for k, v in tolerances.items()}}}
    return head + yaml.safe_dump(body, sort_keys=False)

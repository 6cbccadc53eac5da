"""Depth-consistency verification of pose hypotheses.

Each hypothesis's model is ray-cast at its pose (only the rays of the pixels inside the
projected bounding box; Open3D ``RaycastingScene`` of the mesh in its own frame, cached
per mesh) and compared pixel by pixel with the observed depth ``D`` against the rendered
depth ``R`` (both camera z, metres), with a tolerance

    tau(z) = max(tau_min_m, tau_diam_frac * diameter, noise_k * sigma_1m * z**2)

(the last term follows a structured-light/ToF noise model sigma(z) = sigma_1m * z^2). In a
pipeline config these four are ``verify.tolerances``, set per depth sensor with ``min_score``
(``verify.sensor``, or a cell's own calibration: :mod:`cellpose6d.eval.verify_calibration`).

Per rendered pixel with an observed depth:

* ``|D - R| <= tau``                : inlier (the model explains what the camera saw);
* ``D > R + tau``                   : **free-space violation**: the camera saw *behind* the
  model surface, i.e. its ray passed through space the model would occupy. Impossible if
  the pose were right, whatever else is in the scene;
* ``D < R - tau`` outside the mask  : occluded by something in front: no evidence, ignored;
* ``D < R - tau`` inside the mask   : the instance's own surface is in front of the model
  (pose too deep): an outlier.

Inlier and violation fractions are taken over the non-occluded rendered pixels of the
silhouette eroded by ``edge_px`` (silhouette-edge pixels are mixed and tell little).
``coverage`` = fraction of the instance's observed mask pixels that the rendered model
explains within tau. Combined score::

    score = sqrt(inlier_fraction * coverage) * (1 - free_space_violation) ** violation_power

Scores depend only on the rendered geometry, so symmetric poses of a symmetric part (same
rendering) get the same score: the verifier is symmetry-aware by construction.

Colour edges: on frames with RGB and ``edge_weight`` > 0, the hypotheses of one part whose
depth scores lie within ``edge_margin`` of that part's best are also scored by colour-edge
agreement (:mod:`cellpose6d.verify.edges`), and among them the highest

    (1 - edge_weight) * depth score + edge_weight * edge score

is chosen. Depth cannot tell a box-like part's front from its back when the silhouettes
agree; its internal edges can. The reported ``score`` stays the depth score (thresholds such
as ``min_score`` keep their meaning); the edge score is in ``VerifyScores.edge``.

Classes: where the segmenter leaves an instance's class open (several ``obj_ids`` with their
``obj_probs``), each class's hypotheses compete on ``score + class_prior_weight * ln(p)``: a
class the segmenter finds unlikely must fit clearly better to win. The reported ``score`` is
unchanged.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from ..errors import InputError
from ..geometry.transforms import (DEPTH_STEP_M, DEPTH_STEP_REL, averaged_instance_depth, check_smoothing,
                                   instance_depth_smoothing)
from ..objects.model import ObjectLibrary, ObjectModel
from ..render.model_crop import grid_slices, projected_box, render_model_crop
from ..types import CameraIntrinsics, Frame, Hypothesis, Instance, VerifyScores, mask_box
from .edges import pose_edge_score

# Colour-edge tie-break defaults (module doc): set from benchmarks/edge_verify.py, docs/benchmarks.md.
EDGE_WEIGHT = 0.0
EDGE_MARGIN = 0.1
EDGE_SEARCH_PX = 6
# Class prior among a segmented instance's candidate classes (module doc): set on generated
# frames of three looks, benchmarks/segmentation.py --pipeline-frames, docs/segmentation.md.
CLASS_PRIOR_WEIGHT = 0.2
# Instances whose estimated per-pixel depth noise is at least this are scored on their 3 x 3
# averaged depth (the gate and window of the product's ICP): docs/sensors.md.
SMOOTH_PX = 1
SMOOTH_MIN_NOISE_M = 0.0025

# --------------------------------------------------------------------------------------
# Scoring
# --------------------------------------------------------------------------------------
@dataclass
class _PixelStats:
    n_considered: int
    n_inlier: int
    n_violation: int
    n_mask: int
    n_mask_explained: int


def _tolerance(z: np.ndarray, diameter: float, tau_min_m: float, tau_diam_frac: float,
               noise_k: float, sigma_1m: float) -> np.ndarray:
    return np.maximum(max(tau_min_m, tau_diam_frac * diameter), noise_k * sigma_1m * z.astype(np.float64) ** 2)


def _erode(mask: np.ndarray, px: int) -> np.ndarray:
    if px <= 0 or not mask.any():
        return mask
    k = np.ones((2 * px + 1, 2 * px + 1), np.uint8)
    return cv2.erode(mask.astype(np.uint8), k, borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)


def continuous_band(depth: np.ndarray, mask: np.ndarray, blocked: np.ndarray, rings: int,
                    jump_m: float = DEPTH_STEP_M, jump_rel: float = DEPTH_STEP_REL) -> np.ndarray:
    """(H, W) bool: ``mask`` grown ring by ring, up to ``rings`` times, into the pixels with
    depth (``depth`` (H, W) m, 0 = none) outside ``blocked`` (H, W) bool whose depth is within
    ``jump_m + jump_rel * z`` of a 4-neighbour already in: the surface the mask lies on,
    continued across its rim, not onto a part or floor at another depth."""
    H, W = depth.shape
    vs, us = np.nonzero(mask)
    out = np.array(mask, bool, copy=True)
    if vs.size == 0 or rings <= 0:
        return out
    v0, v1 = max(int(vs.min()) - rings, 0), min(int(vs.max()) + rings + 1, H)
    u0, u1 = max(int(us.min()) - rings, 0), min(int(us.max()) + rings + 1, W)
    z = depth[v0:v1, u0:u1].astype(np.float64)
    reg = out[v0:v1, u0:u1]
    free = (z > 0) & ~blocked[v0:v1, u0:u1] & ~reg
    jump = jump_m + jump_rel * z
    for _ in range(int(rings)):
        take = np.zeros_like(reg)
        for dv, du in ((0, 1), (0, -1), (1, 0), (-1, 0)):  # the neighbour at (v + dv, u + du)
            a = (slice(max(-dv, 0), reg.shape[0] - max(dv, 0)), slice(max(-du, 0), reg.shape[1] - max(du, 0)))
            b = (slice(max(dv, 0), reg.shape[0] - max(-dv, 0)), slice(max(du, 0), reg.shape[1] - max(-du, 0)))
            take[a] |= free[a] & reg[b] & (np.abs(z[a] - z[b]) < jump[a])
        if not take.any():
            break
        reg |= take
        free &= ~take
    return out


class DepthVerifier:
    """Scores pose hypotheses by depth consistency (see module doc).

    Args:
        tau_min_m: smallest depth tolerance (m).
        tau_diam_frac: tolerance as a fraction of the part diameter.
        sigma_1m: depth noise std at 1 m (m); noise grows with z^2.
        noise_k: tolerance in noise sigmas.
        edge_px: silhouette erosion (px) before counting inliers/violations.
        min_pixels: fewer usable rendered pixels -> score 0 ("cannot be verified").
        violation_power: exponent of (1 - free_space_violation) in the score.
        edge_weight: weight of the colour-edge score among close hypotheses (0: depth only).
        edge_margin: hypotheses of a part within this of its best depth score are close.
        edge_tau_px: chamfer truncation distance (px).
        edge_search_px: the model's edges are matched at image shifts up to this (px).
        edge_crease_deg: model edges where neighbouring triangle normals differ by more (deg).
        ray_stride: score on the pixels whose row and column are multiples of this (1: every
            pixel; 2: a quarter of the rays); ``edge_px`` then counts grid steps, each grid
            pixel stands for ray_stride^2 pixels against ``min_pixels``.
        class_prior_weight: where a segmenter left an instance's class open (``obj_probs``
            over several ``obj_ids``), the hypotheses of its classes are ranked by score +
            this x ln(class probability): the segmenter's belief and the fit decide together
            (0: the fit alone). Instances with one class (GT masks) are unaffected.
        smooth_px, smooth_min_noise_m: score against the depth averaged over each instance's
            own pixels in a (2 smooth_px + 1)^2 window where its estimated per-pixel noise is at
            least smooth_min_noise_m m (:meth:`verification_depth`; default 3 x 3 at >= 2.5 mm,
            the product ICP's); smooth_px 0: the depth as measured.
        smooth_band_px: the averaging also covers the pixels up to this many rings beyond an
            averaged instance's mask that continue its depth (valid, in no other instance's
            mask, each within 4 mm + 1 % of depth of a neighbour already taken): a segmenter's
            mask that misses the rim of its part would otherwise leave a correct pose's
            silhouette there on the raw, noisy depth (0: the mask's own pixels only).
    """

    name = "depth"

    def __init__(self, tau_min_m: float = 0.005, tau_diam_frac: float = 0.02, sigma_1m: float = 0.0015,
                 noise_k: float = 3.0, edge_px: int = 1, min_pixels: int = 20,
                 violation_power: float = 1.0, edge_weight: float = EDGE_WEIGHT, edge_margin: float = EDGE_MARGIN,
                 edge_tau_px: float = 4.0, edge_search_px: int = EDGE_SEARCH_PX, edge_crease_deg: float = 30.0,
                 ray_stride: int = 1, class_prior_weight: float = CLASS_PRIOR_WEIGHT, smooth_px: int = SMOOTH_PX,
                 smooth_min_noise_m: float = SMOOTH_MIN_NOISE_M, smooth_band_px: int = 6) -> None:
        if tau_min_m <= 0 or tau_diam_frac < 0 or sigma_1m < 0 or noise_k < 0:
            raise InputError("DepthVerifier tolerances must be >= 0 (tau_min_m > 0), in metres")
        if not (0.0 <= edge_weight <= 1.0 and 0.0 <= edge_margin <= 1.0 and edge_tau_px > 0
                and edge_search_px >= 0 and 0.0 < edge_crease_deg < 180.0):
            raise InputError(f"DepthVerifier edge settings: expected edge_weight and edge_margin in [0, 1], "
                             f"edge_tau_px > 0 px, edge_search_px >= 0 px, edge_crease_deg in (0, 180) degrees; "
                             f"got {edge_weight}, {edge_margin}, {edge_tau_px}, {edge_search_px}, {edge_crease_deg}")
        self.tau_min_m = float(tau_min_m)
        self.tau_diam_frac = float(tau_diam_frac)
        self.sigma_1m = float(sigma_1m)
        self.noise_k = float(noise_k)
        self.edge_px = int(edge_px)
        self.min_pixels = int(min_pixels)
        self.violation_power = float(violation_power)
        self.edge_weight = float(edge_weight)
        self.edge_margin = float(edge_margin)
        self.edge_tau_px = float(edge_tau_px)
        self.edge_search_px = int(edge_search_px)
        self.edge_crease_deg = float(edge_crease_deg)
        if int(ray_stride) < 1:
            raise InputError(f"DepthVerifier ray_stride must be an integer >= 1 (pixels), got {ray_stride}")
        self.ray_stride = int(ray_stride)
        if not 0.0 <= class_prior_weight <= 10.0:
            raise InputError(f"DepthVerifier class_prior_weight must be in [0, 10], got {class_prior_weight}")
        self.class_prior_weight = float(class_prior_weight)
        self.smooth_px, self.smooth_min_noise_m = check_smoothing(smooth_px, smooth_min_noise_m, InputError,
                                                                  "DepthVerifier ")
        if isinstance(smooth_band_px, bool) or not isinstance(smooth_band_px, (int, np.integer)) \
                or not 0 <= smooth_band_px <= 32:
            raise InputError(f"DepthVerifier smooth_band_px must be an integer in [0, 32] pixels, got {smooth_band_px}")
        self.smooth_band_px = int(smooth_band_px)

    # -- one hypothesis -------------------------------------------------------------------
    def score_pose(self, depth: np.ndarray, K: CameraIntrinsics, model: ObjectModel,
                   T_cam_obj: np.ndarray, mask: np.ndarray | None) -> VerifyScores:
        """VerifyScores of ``model`` at ``T_cam_obj`` (4x4, m) against ``depth`` (H, W) float32 m
        and the instance ``mask`` (H, W) bool (None: coverage is measured on the rendered
        silhouette's own pixels instead)."""
        box = None
        if mask is not None and mask.any():
            # Render over the union of the model's box and the mask's box so coverage sees every mask pixel.
            mb = projected_box(model.mesh, T_cam_obj, K)
            ub = mask_box(mask)
            box = ub if mb is None else (min(mb[0], ub[0]), min(mb[1], ub[1]), max(mb[2], ub[2]), max(mb[3], ub[3]))
        r = render_model_crop(model.mesh, T_cam_obj, K, box, self.ray_stride)
        if r is None:
            return VerifyScores(0.0, 1.0, 0.0, 0.0)
        R, box = r
        grid = grid_slices(box, self.ray_stride)
        D = depth[grid]
        M = mask[grid] if mask is not None else None
        st = self._stats(R, D, M, model.diameter)
        return self._combine(st)

    def _stats(self, R: np.ndarray, D: np.ndarray, M: np.ndarray | None, diameter: float) -> _PixelStats:
        rend = R > 0
        tau = _tolerance(np.where(rend, R, D), diameter, self.tau_min_m, self.tau_diam_frac, self.noise_k,
                         self.sigma_1m)
        valid = rend & (D > 0)
        diff = D.astype(np.float64) - R.astype(np.float64)
        inside = M if M is not None else np.zeros_like(rend)
        occluded = valid & (diff < -tau) & ~inside
        considered = valid & _erode(rend, self.edge_px) & ~occluded
        inl = considered & (np.abs(diff) <= tau)
        viol = considered & (diff > tau)
        if M is not None:
            mv = M & (D > 0)
            n_mask = int(mv.sum())
            n_expl = int((mv & valid & (np.abs(diff) <= tau)).sum())
        else:  # no mask: the rendered silhouette stands in for the instance
            n_mask = int(valid.sum())
            n_expl = int((valid & (np.abs(diff) <= tau)).sum())
        return _PixelStats(int(considered.sum()), int(inl.sum()), int(viol.sum()), n_mask, n_expl)

    def _combine(self, st: _PixelStats) -> VerifyScores:
        if st.n_considered * self.ray_stride ** 2 < self.min_pixels:  # min_pixels counts full-resolution pixels
            # Out of view, entirely occluded or no depth: cannot be verified -> low score.
            return VerifyScores(0.0, 1.0, st.n_mask_explained / max(st.n_mask, 1), 0.0)
        inl = st.n_inlier / st.n_considered
        viol = st.n_violation / st.n_considered
        cov = st.n_mask_explained / max(st.n_mask, 1)
        score = float(np.sqrt(inl * cov) * (1.0 - viol) ** self.violation_power)
        return VerifyScores(float(inl), float(viol), float(cov), float(np.clip(score, 0.0, 1.0)))

    # -- stage API ------------------------------------------------------------------------
    def verify(self, frame: Frame, instances: list[Instance], hypotheses: list[Hypothesis],
               library: ObjectLibrary) -> list[VerifyScores]:
        """One VerifyScores per hypothesis (same order). A hypothesis whose instance is not in
        ``instances`` is scored without a mask; a frame without depth gives score 0 with a
        note on the hypothesis (it is reported, not dropped)."""
        if not isinstance(frame, Frame):
            raise InputError(f"expected a cellpose6d.Frame, got {type(frame).__name__}")
        masks = {inst.instance_id: inst.mask for inst in instances}
        for iid, m in masks.items():
            if m.shape != frame.shape:
                raise InputError(f"instance {iid} mask is {m.shape}, frame is {frame.shape}")
        depth, averaged = self._verification_depth(frame, instances) if hypotheses else (None, set())
        out: list[VerifyScores] = []
        for h in hypotheses:
            if depth is None:
                h.notes.append("not verified: the frame has no depth")
                out.append(VerifyScores())
                continue
            m = masks.get(h.instance_id)
            s = self.score_pose(depth, frame.intrinsics, library[h.obj_id], h.T_cam_obj, m)
            if s.score == 0.0 and s.inlier_fraction == 0.0:
                h.notes.append("not verifiable: model out of view, fully occluded or no depth under it")
            out.append(replace(s, averaged=True) if h.instance_id in averaged else s)
        return out

    def verification_depth(self, frame: Frame, instances: list[Instance]) -> np.ndarray | None:
        """The (H, W) float32 depth (m) the hypotheses are scored against: the frame's, or with
        ``smooth_px`` > 0 a copy in which each instance whose estimated per-pixel noise is at
        least ``smooth_min_noise_m`` has its own pixels' depths (and, with ``smooth_band_px``,
        those of :func:`continuous_band` around its mask) replaced by their window means
        (:func:`~cellpose6d.geometry.transforms.averaged_instance_depth`, the averaging and gate
        of the refiners' ``smooth_px``). Where the sensor's noise is comparable to the tolerance,
        a correct pose's inliers are otherwise a coin toss; the averaged depth keeps the
        tolerance's meaning. None without depth."""
        return self._verification_depth(frame, instances)[0]

    def _verification_depth(self, frame: Frame, instances: list[Instance]) -> tuple[np.ndarray | None, set[int]]:
        """(:meth:`verification_depth`, the ids of the instances averaged in it)."""
        if frame.depth is None or self.smooth_px <= 0:
            return frame.depth, set()
        out, ids = None, set()
        taken = None
        for inst in instances:
            avg = averaged_instance_depth(frame.depth, inst.mask, self.smooth_px, self.smooth_min_noise_m)
            if avg is None:
                continue
            us, vs, zs = avg
            if self.smooth_band_px > 0:
                if taken is None:
                    taken = np.zeros(frame.depth.shape, np.uint16)
                    for other in instances:
                        taken += other.mask
                region = continuous_band(frame.depth, inst.mask, taken > inst.mask, self.smooth_band_px)
                us, vs, zs, _ = instance_depth_smoothing(frame.depth, region, self.smooth_px)
            if out is None:
                out = frame.depth.copy()
            out[vs, us] = zs
            ids.add(inst.instance_id)
        return (frame.depth if out is None else out), ids

    def choose_best(self, frame: Frame, instances: list[Instance], hypotheses: list[Hypothesis],
                    library: ObjectLibrary, scores: list[VerifyScores] | None = None
                    ) -> list[tuple[Hypothesis, VerifyScores]]:
        """Best (hypothesis, scores) per instance, by verification score (ties: higher
        estimator score), sorted by instance_id; with RGB and ``edge_weight`` > 0 the close
        ones are decided by the combined score (module doc). Picks the object class as well
        as the pose when an instance has hypotheses of several objects. Every instance with
        at least one hypothesis is returned, however low its score."""
        if scores is None:
            scores = self.verify(frame, instances, hypotheses, library)
        if len(scores) != len(hypotheses):
            raise InputError(f"got {len(scores)} scores for {len(hypotheses)} hypotheses")
        prior = class_prior(instances, hypotheses, self.class_prior_weight)
        if self.edge_weight <= 0.0 or frame.rgb is None or frame.depth is None:
            return best_per_instance(hypotheses, scores, prior=prior)
        masks = {inst.instance_id: inst.mask for inst in instances}
        scores = [s if s.edge is None else replace(s, edge=None) for s in scores]  # measured below, afresh
        for i in close_contenders(hypotheses, scores, self.edge_margin):
            h = hypotheses[i]
            e = pose_edge_score(frame.rgb, frame.intrinsics, library[h.obj_id].mesh, h.T_cam_obj,
                                masks.get(h.instance_id), self.edge_tau_px, self.edge_search_px,
                                self.edge_crease_deg)
            scores[i] = replace(scores[i], edge=e)
        return best_per_instance(hypotheses, scores, self.edge_weight, prior)


def class_prior_term(p: float, weight: float) -> float:
    """``weight`` x ln(p), p floored at 1e-3: what a class of probability ``p`` adds to its
    hypotheses' ranking value (:func:`best_per_instance`)."""
    return weight * float(np.log(max(p, 1e-3)))


def class_prior(instances: list[Instance], hypotheses: list[Hypothesis], weight: float) -> list[float] | None:
    """Per hypothesis :func:`class_prior_term` of its class under its instance's ``obj_probs``
    (a class the instance does not name has p = 0; hypotheses of instances without
    probabilities get 0), or None where no instance has probabilities over several classes."""
    if weight <= 0.0:
        return None
    probs = {i.instance_id: dict(zip(i.obj_ids, i.obj_probs)) for i in instances
             if len(i.obj_probs) > 1 and len(set(i.obj_ids)) > 1}
    if not probs:
        return None
    return [class_prior_term(probs[h.instance_id].get(h.obj_id, 0.0), weight) if h.instance_id in probs else 0.0
            for h in hypotheses]


def close_contenders(hypotheses: list[Hypothesis], scores: list[VerifyScores], margin: float) -> list[int]:
    """Indices of the hypotheses whose depth score is within ``margin`` of the best of their
    instance, for the instances with at least two such (the others have a clear winner)."""
    best: dict[int, float] = {}
    for h, s in zip(hypotheses, scores):
        best[h.instance_id] = max(best.get(h.instance_id, -1.0), s.score)
    close: dict[int, list[int]] = {}
    for i, (h, s) in enumerate(zip(hypotheses, scores)):
        if s.score >= best[h.instance_id] - margin:
            close.setdefault(h.instance_id, []).append(i)
    return [i for idx in close.values() if len(idx) > 1 for i in idx]


def best_per_instance(hypotheses: list[Hypothesis], scores: list[VerifyScores], edge_weight: float = 0.0,
                      prior: list[float] | None = None) -> list[tuple[Hypothesis, VerifyScores]]:
    """Best (hypothesis, scores) per instance by verification score (ties: higher estimator
    score), sorted by instance_id; every instance with a hypothesis is kept. When some of an
    instance's scores carry an edge score, the best of those by ``(1 - edge_weight) * score +
    edge_weight * edge`` wins (they are the close contenders; the rest are beaten on depth).
    ``prior``: per hypothesis, a term added to the ranking value (:func:`class_prior`)."""
    best: dict[int, tuple[tuple, tuple[Hypothesis, VerifyScores]]] = {}  # instance -> (ranking key, choice)

    def key(h: Hypothesis, s: VerifyScores, a: float) -> tuple[bool, float, float]:
        if s.edge is None:
            return (False, s.score + a, h.score)
        return (True, (1.0 - edge_weight) * s.score + edge_weight * s.edge + a, h.score)

    for i, (h, s) in enumerate(zip(hypotheses, scores)):
        k = key(h, s, 0.0 if prior is None else prior[i])
        cur = best.get(h.instance_id)
        if cur is None or k > cur[0]:
            best[h.instance_id] = (k, (h, s))
    return [best[k][1] for k in sorted(best)]

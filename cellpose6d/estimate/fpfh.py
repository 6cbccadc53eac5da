"""FPFH + RANSAC global registration (Open3D): the classical initial-pose baseline.

Per instance and candidate object: the observed points (mask pixels with depth) and the
model's surface samples are voxel-subsampled at ``voxel_frac`` x the object diameter, FPFH
features are computed on both (model features cached per object), and
``registration_ransac_based_on_feature_matching`` finds the rigid transform.

Direction: the observed points are registered onto the full model (scene -> model, source =
observed) and the result inverted; on partial views that keeps more true poses than the
tutorial's model -> scene direction. Normals of the observed points are
estimated and turned towards the camera; the model's come from the mesh (outward), so both
sides' features agree.

Several hypotheses per part: the distinct modes of the RANSAC restarts and the 180-degree
flips of the best one about the part's principal axes (those that look alike both ways
round, see ``estimate.hypotheses``), each polished, at most ``hypotheses`` per (instance,
object) and best first. Partial views of boxes, cans and elongated parts fit a flipped pose
almost as well as the right one, so which of them is right is left to the depth verifier
after refinement (the Pipeline refines and verifies every hypothesis) rather than to the
feature-matching fitness.

Deterministic and thread-safe: each RANSAC and polish ICP runs under ``open3d_threads``
(one Open3D thread, the seed set right before the RANSAC, the process-wide Open3D lock
held), so results are bitwise repeatable across calls and across threads.
"""
from __future__ import annotations

import numpy as np
import open3d as o3d

from ..errors import ConfigError
from ..geometry.clouds import open3d_threads, voxel_subsample
from ..geometry.transforms import instance_points, invert, make_pose
from ..objects.cache import dense_model_points, model_cache
from ..objects.model import ObjectLibrary, ObjectModel
from ..types import Frame, Hypothesis, Instance
from .base import Estimator
from .hypotheses import distinct, plausible_flips

_reg = o3d.pipelines.registration
DIRECTIONS = ("scene_to_model", "model_to_scene")


class FPFHRansacEstimator(Estimator):
    """Args (radii and distances are multiples of the voxel size, which is a fraction of the
    object diameter):
        voxel_frac: voxel = voxel_frac * diameter.
        normal_radius_mult / feature_radius_mult: normal and FPFH search radii.
        distance_mult: RANSAC inlier distance.
        max_iterations / confidence: RANSAC stopping (Open3D stops early at the confidence).
        edge_length_check: Open3D edge-length pruning ratio (0 = off).
        mutual_filter: keep only mutual nearest feature matches.
        direction: "scene_to_model" (default) or "model_to_scene".
        min_points: fewer observed points than this -> a score-0 hypothesis with a note.
        model_points_n: mesh samples the model features are computed from.
        restarts: RANSAC runs per (instance, object) with seeds seed, seed + 1, ...; the one
            explaining most observed points is kept.
        polish: polish each RANSAC result by a short Open3D point-to-plane ICP against the
            model's camera-facing samples and judge it by the fraction of observed points
            within ``polish_inlier_mult`` x voxel (a tighter, fairer test than RANSAC's own
            1.5-voxel inlier count, which near-symmetric plates pass in wrong poses too).
        polish_iterations / polish_inlier_mult: that ICP's iterations and inlier distance.
        screen_top_k: when an instance has more candidate objects than this (classical
            segmentation: every library object), each gets one RANSAC first and only the
            best ``screen_top_k`` get the other restarts (None = all get all).
        size_gate: with several candidates, an object whose diameter x size_gate is smaller
            than the observed points' extent is skipped (score 0, with a note).
        hypotheses: at most this many hypotheses per (instance, object): the best RANSAC
            result, then the other distinct restart modes and the flips of the best, by
            fitness (1 = the single best, as a plain RANSAC estimator).
        flips: offer the 180-degree flips about the principal axes whose flipped surface
            lies within ``flip_max_mismatch`` x diameter of the unflipped one on average.
        turn_steps: turns about each principal axis by multiples of 360 / turn_steps
            degrees are offered under the same test (2 = the half-turns only; e.g. 6 adds
            60-degree turns of parts of near revolution such as a mug or a bottle).
        mode_min_sep: hypotheses closer than this x diameter (mean model-point distance,
            i.e. the ADD between them) are one hypothesis; 0.1 = the accuracy criterion.
        seed: RANSAC seed; threads: Open3D threads during RANSAC and the polish (1 = bitwise
            repeatable; None = Open3D's current count, faster but not repeatable).
    """

    name = "fpfh"
    needs_depth = True

    def __init__(self, voxel_frac: float = 0.05, normal_radius_mult: float = 2.0,
                 feature_radius_mult: float = 5.0, distance_mult: float = 1.5,
                 max_iterations: int = 3000, confidence: float = 0.999, edge_length_check: float = 0.9,
                 mutual_filter: bool = False, direction: str = "scene_to_model", min_points: int = 30,
                 model_points_n: int = 8000, restarts: int = 5, polish: bool = True, polish_iterations: int = 10,
                 polish_inlier_mult: float = 0.6, screen_top_k: int | None = 2, size_gate: float | None = 1.3,
                 hypotheses: int = 6, flips: bool = True, flip_max_mismatch: float = 0.1, turn_steps: int = 2,
                 mode_min_sep: float = 0.1, seed: int = 0, threads: int | None = 1) -> None:
        if not 0 < voxel_frac < 1:
            raise ConfigError(f"voxel_frac must be in (0, 1) (fraction of the object diameter), got {voxel_frac}")
        if direction not in DIRECTIONS:
            raise ConfigError(f"fpfh direction {direction!r}; expected one of {DIRECTIONS}")
        if max_iterations < 1 or not 0 < confidence <= 1:
            raise ConfigError(f"need max_iterations >= 1 and 0 < confidence <= 1, got {max_iterations}, {confidence}")
        self.voxel_frac = float(voxel_frac)
        self.normal_radius_mult, self.feature_radius_mult = float(normal_radius_mult), float(feature_radius_mult)
        self.distance_mult = float(distance_mult)
        self.max_iterations, self.confidence = int(max_iterations), float(confidence)
        self.edge_length_check, self.mutual_filter = float(edge_length_check), bool(mutual_filter)
        self.direction, self.min_points = direction, int(min_points)
        self.model_points_n, self.seed, self.threads = int(model_points_n), int(seed), threads
        if restarts < 1:
            raise ConfigError(f"restarts must be >= 1, got {restarts}")
        self.restarts, self.polish, self.polish_iterations = int(restarts), bool(polish), int(polish_iterations)
        self.polish_inlier_mult = float(polish_inlier_mult)
        self.screen_top_k = None if screen_top_k is None else max(1, int(screen_top_k))
        self.size_gate = None if size_gate is None else float(size_gate)
        if hypotheses < 1:
            raise ConfigError(f"hypotheses must be >= 1 (per instance and object), got {hypotheses}")
        if not 0 < flip_max_mismatch < 1 or not 0 <= mode_min_sep < 1:
            raise ConfigError(f"need 0 < flip_max_mismatch < 1 and 0 <= mode_min_sep < 1 (fractions of the "
                              f"diameter), got {flip_max_mismatch}, {mode_min_sep}")
        if turn_steps < 2:
            raise ConfigError(f"turn_steps must be >= 2 (2 = half-turns), got {turn_steps}")
        self.hypotheses, self.flips, self.turn_steps = int(hypotheses), bool(flips), int(turn_steps)
        self.flip_max_mismatch, self.mode_min_sep = float(flip_max_mismatch), float(mode_min_sep)

    # -- features ------------------------------------------------------------------------------
    def _features(self, pcd: o3d.geometry.PointCloud, voxel: float):
        return _reg.compute_fpfh_feature(
            pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=self.feature_radius_mult * voxel, max_nn=100))

    def model_features(self, model: ObjectModel):
        """(voxel-subsampled model cloud with normals, its FPFH), cached per model."""
        c = model_cache(model)
        key = ("fpfh", self.voxel_frac, self.feature_radius_mult, self.model_points_n)
        if key not in c:
            voxel = self.voxel_frac * model.diameter
            pts, nrm = dense_model_points(model, self.model_points_n)
            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
            pcd.normals = o3d.utility.Vector3dVector(nrm)
            pcd = pcd.voxel_down_sample(voxel)
            pcd.normalize_normals()
            c[key] = (pcd, self._features(pcd, voxel))
        return c[key]

    def scene_features(self, observed: np.ndarray, voxel: float):
        """(voxel-subsampled observed cloud with camera-facing normals, its FPFH)."""
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(voxel_subsample(observed, voxel)))
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=self.normal_radius_mult * voxel, max_nn=30))
        pcd.orient_normals_towards_camera_location(np.zeros(3))
        return pcd, self._features(pcd, voxel)

    # -- registration --------------------------------------------------------------------------
    def register(self, observed: np.ndarray, model: ObjectModel, seeds: range | None = None,
                 scene=None) -> tuple[np.ndarray, float, int]:
        """(T_cam_obj 4x4, fitness in [0, 1], RANSAC inlier correspondences) for (N, 3)
        camera-frame observed points (m) against ``model``: the best of one RANSAC per seed
        (default ``restarts`` seeds from ``seed``). ``scene``: precomputed scene_features."""
        return max(self.register_all(observed, model, seeds, scene), key=lambda r: r[1])

    def register_all(self, observed: np.ndarray, model: ObjectModel, seeds: range | None = None,
                     scene=None) -> list[tuple[np.ndarray, float, int]]:
        """[(T_cam_obj, fitness, RANSAC inliers)], one per seed in seed order (see register)."""
        voxel = self.voxel_frac * model.diameter
        mp, mf = self.model_features(model)
        sp, sf = scene if scene is not None else self.scene_features(observed, voxel)
        out = []
        with open3d_threads(self.threads):  # pinned once; each RANSAC seeds inside
            for sd in (seeds if seeds is not None else range(self.seed, self.seed + self.restarts)):
                T, fit, n_inl = self._ransac(sp, sf, mp, mf, voxel, sd)
                if self.polish and n_inl >= 3:
                    T, fit = self._polish(sp, model, T, voxel)
                out.append((T, fit, n_inl))
        return out

    def alternatives(self, runs: list[tuple[np.ndarray, float, int]], model: ObjectModel, scene
                     ) -> list[tuple[np.ndarray, float, int, str]]:
        """The hypotheses of one (instance, object) from its RANSAC ``runs`` (register_all):
        [(T_cam_obj, fitness, inliers, label)], best fitness first, pairwise at least
        ``mode_min_sep`` x diameter apart, at most ``hypotheses``. Flips of the best run are
        polished like the runs (their fitness is then comparable)."""
        order = sorted(range(len(runs)), key=lambda i: -runs[i][1])  # stable: ties keep seed order
        best = runs[order[0]]
        cands = [(runs[i][0], runs[i][1], runs[i][2], f"ransac-{i}") for i in order]
        if self.hypotheses > 1 and self.flips and best[2] >= 3:
            sp = scene[0]
            voxel = self.voxel_frac * model.diameter
            for name, F in plausible_flips(model, self.flip_max_mismatch, steps=self.turn_steps):
                T = best[0] @ F
                fit = best[1]
                if self.polish:
                    T, fit = self._polish(sp, model, T, voxel)
                cands.append((T, fit, best[2], name))
        head, rest = cands[0], sorted(cands[1:], key=lambda c: -c[1])
        kept = distinct(model, [(c[0], c[1], c[3]) for c in [head] + rest], self.mode_min_sep, self.hypotheses)
        inl = {c[3]: c[2] for c in cands}
        return [(T, fit, inl[lbl], lbl) for T, fit, lbl in kept]

    def _ransac(self, sp, sf, mp, mf, voxel: float, seed: int) -> tuple[np.ndarray, float, int]:
        dist = self.distance_mult * voxel
        checkers = [_reg.CorrespondenceCheckerBasedOnDistance(dist)]
        if self.edge_length_check > 0:
            checkers.insert(0, _reg.CorrespondenceCheckerBasedOnEdgeLength(self.edge_length_check))
        if self.direction == "scene_to_model":
            src, dst, fs, fd = sp, mp, sf, mf
        else:
            src, dst, fs, fd = mp, sp, mf, sf
        with open3d_threads(self.threads, seed=seed):
            res = _reg.registration_ransac_based_on_feature_matching(
                src, dst, fs, fd, self.mutual_filter, dist, _reg.TransformationEstimationPointToPoint(False), 3,
                checkers, _reg.RANSACConvergenceCriteria(self.max_iterations, self.confidence))
        T = np.asarray(res.transformation, dtype=np.float64)
        T_cam_obj = invert(T) if self.direction == "scene_to_model" else T
        n_inl = len(res.correspondence_set)
        # Fitness as the fraction of observed points explained, whichever the direction.
        fit = float(res.fitness) if self.direction == "scene_to_model" else n_inl / max(len(sp.points), 1)
        return T_cam_obj, min(1.0, fit), n_inl

    def _polish(self, sp, model: ObjectModel, T_cam_obj: np.ndarray, voxel: float) -> tuple[np.ndarray, float]:
        """Short point-to-plane ICP of the subsampled observed points onto the model samples
        facing the camera at the RANSAC pose; (T_cam_obj, fraction of observed points within
        polish_inlier_mult x voxel)."""
        pts, nrm = dense_model_points(model, None)
        p_cam = pts @ T_cam_obj[:3, :3].T + T_cam_obj[:3, 3]
        vis = np.einsum("ij,ij->i", nrm @ T_cam_obj[:3, :3].T, -p_cam) > 0
        if vis.sum() < 10:
            vis[:] = True
        tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[vis]))
        tgt.normals = o3d.utility.Vector3dVector(nrm[vis])
        crit = _reg.ICPConvergenceCriteria(1e-6, 1e-6, self.polish_iterations)
        with open3d_threads(self.threads):
            res = _reg.registration_icp(sp, tgt, 2.0 * voxel, invert(T_cam_obj),
                                        _reg.TransformationEstimationPointToPlane(), crit)
            ev = _reg.evaluate_registration(sp, tgt, self.polish_inlier_mult * voxel, res.transformation)
        T = invert(np.asarray(res.transformation, dtype=np.float64))
        return T, float(ev.fitness)

    def estimate(self, frame: Frame, instances: list[Instance], library: ObjectLibrary) -> list[Hypothesis]:
        """Up to ``hypotheses`` hypotheses per (instance, candidate object), best first;
        ``obj_ids == []`` = every library object. score = fraction of the observed points the
        pose explains (after the polish: within ``polish_inlier_mult`` x voxel; without:
        RANSAC's inlier distance)."""
        out: list[Hypothesis] = []
        for inst in instances:
            names = list(inst.obj_ids) if inst.obj_ids else library.names
            pts = (instance_points(frame.depth, frame.intrinsics, inst.mask) if frame.depth is not None
                   else np.zeros((0, 3)))
            out.extend(self._estimate_instance(inst, pts, [library[n] for n in names]))
        return out

    def _estimate_instance(self, inst: Instance, pts: np.ndarray, models: list[ObjectModel]) -> list[Hypothesis]:
        def placeholder(model: ObjectModel, note: str) -> Hypothesis:
            # No pose can be estimated: a placeholder at the observed centroid with score 0.
            t = pts.mean(axis=0) if len(pts) else np.zeros(3)
            return Hypothesis(obj_id=model.name, T_cam_obj=make_pose(np.eye(3), t), score=0.0,
                              instance_id=inst.instance_id, estimator=self.name, notes=[note])

        if len(pts) < self.min_points:
            return [placeholder(m, f"fpfh: only {len(pts)} observed points (< {self.min_points}); no pose estimated")
                    for m in models]
        ext = _extent(pts)
        screening = self.screen_top_k is not None and len(models) > self.screen_top_k and self.restarts > 1
        seeds_first = range(self.seed, self.seed + 1) if screening else None
        res: dict[str, tuple] = {}  # name -> (model, [RANSAC runs])
        scenes: dict[float, tuple] = {}
        hyps: dict[str, list[Hypothesis]] = {}
        for m in models:
            if self.size_gate is not None and len(models) > 1 and ext > self.size_gate * m.diameter:
                hyps[m.name] = [placeholder(m, f"fpfh: observed extent {ext * 1e3:.0f} mm > {self.size_gate} x "
                                              f"diameter {m.diameter * 1e3:.0f} mm; not this object")]
                continue
            voxel = self.voxel_frac * m.diameter
            if voxel not in scenes:
                scenes[voxel] = self.scene_features(pts, voxel)
            res[m.name] = (m, self.register_all(pts, m, seeds_first, scenes[voxel]))
        top = set(res)
        if screening:
            # The remaining restarts (and alternative hypotheses) only for the objects that
            # explained the points best.
            top = set(sorted(res, key=lambda n: -max(r[1] for r in res[n][1]))[: self.screen_top_k])
            for n in sorted(top):
                m, first = res[n]
                more = self.register_all(pts, m, range(self.seed + 1, self.seed + self.restarts),
                                         scenes[self.voxel_frac * m.diameter])
                res[n] = (m, first + more)
        for n, (m, runs) in res.items():
            if n in top:
                alts = self.alternatives(runs, m, scenes[self.voxel_frac * m.diameter])
            else:
                T, fit, n_inl = max(runs, key=lambda r: r[1])
                alts = [(T, fit, n_inl, "ransac")]
            out = []
            for T, fit, n_inl, label in alts:
                h = Hypothesis(obj_id=m.name, T_cam_obj=T, score=fit, instance_id=inst.instance_id,
                               estimator=self.name, extras={"fpfh_inliers": n_inl, "fpfh_hypothesis": label})
                if n_inl < 3:
                    h.score = 0.0
                    h.notes.append("fpfh: RANSAC found no consistent correspondences")
                out.append(h)
            hyps[n] = out
        return [h for m in models for h in hyps[m.name]]


def _extent(pts: np.ndarray) -> float:
    """Robust bounding-box diagonal (m) of (N, 3) points: 2nd to 98th percentile per axis."""
    lo, hi = np.percentile(pts, [2, 98], axis=0)
    return float(np.linalg.norm(hi - lo))

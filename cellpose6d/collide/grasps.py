"""Grasp filter: which grasps of a posed part the cell's parallel-jaw gripper can execute.

For each grasp of the part's GraspSet (``T_obj_grasp``, TCP frame: z = approach, x =
closing), ``T_cam_tcp = T_cam_obj @ T_obj_grasp`` and the jaw opening is
``min(width + margin, max_opening)``. A grasp is dropped, in this order (cheapest first):

1. ``width``:     the part needs more than the stroke (or less than ``min_opening``);
2. ``cone``:      the approach axis (TCP z, in the base frame) is more than
                  ``max_approach_angle`` from ``approach_dir_base`` (without ``T_base_cam``
                  the camera's viewing direction +z stands in for it);
3. ``collision``: a gripper box (palm, fingers; fcl primitives, grown by
                  ``safety_margin_m``) intersects the scene without the target (static
                  boxes, observed-surface BVH, other parts): fcl's narrow phase on the
                  pairs whose axis-aligned world bounds overlap (a numpy broad phase);
4. ``target``:    a gripper box (grown by ``target_margin_m``) intersects the target's own mesh;
5. ``inside``:    a gripper box centre lies inside a part mesh (BVHs are surfaces: a box
                  entirely inside a mesh would otherwise pass);
6. ``occluded``:  points sampled on the (grown) gripper boxes lie behind the observed depth (space
                  the camera could not see: unknown, treated as occupied), except behind
                  the target's own pixels.

The rest are ranked by ``w_clearance * min(clearance, cap) / cap + w_angle * (1 - angle /
max_angle) + w_score * grasp score``, clearance = fcl distance of the gripper to the scene
without the target (capped at ``clearance_cap``). With ``max_free_grasps`` the tests 3-6 run
lazily, in the ranking's order, until the best few are certain (``filter_grasps``).

**Grasp-ready decision** (:func:`grasp_ready_decision`): a part is grasp-ready when its
pose is plausible (no penetration beyond tolerance, see ``collide.scene``), its
verification score is at least ``min_verify_score`` and at least one grasp survived.
"""
from __future__ import annotations

import inspect
import time
from functools import lru_cache
from dataclasses import dataclass, field

import fcl
import numpy as np

from ..cell import Cell, GripperGeometry
from ..errors import ConfigError, InputError
from ..objects.model import ObjectLibrary
from ..types import Frame, Grasp, Hypothesis, Instance, VerifyScores
from ..objects.gripper import gripper_boxes
from .scene import (CollisionScene, FclPool, Plausibility, ScenePart, box_object, quat_wxyz, quat_wxyz_as,
                    rotations_valid)

REASONS = ("width", "cone", "collision", "target", "inside", "occluded")
# The lazy check (``max_free_grasps``) tests this many grasps first, then, when their best are
# not yet certain, all the others at once: the tests are vectorised over a batch and cost
# mostly per batch, so more, smaller batches cost more than the grasps they leave unchecked.
LAZY_FIRST_BATCH = 12


@dataclass
class GraspReport:
    """Collision/grasp outcome of one posed part.

    grasps: the best ``max_grasps`` feasible grasps, best first. feasible: (G,) bool per
    grasp of the part's grasp set (the filter's decision). rejected: reason -> count.
    n_unchecked: grasps the lazy check (``max_free_grasps``) left unchecked (not feasible,
    not in ``rejected``).
    """

    name: str
    obj_id: str
    instance_id: int
    plausible: bool = True
    penetration_m: float = 0.0
    plausibility: Plausibility | None = None
    grasps: list[Grasp] = field(default_factory=list)
    n_grasps: int = 0
    n_feasible: int = 0
    n_unchecked: int = 0
    feasible: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    rejected: dict[str, int] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    time_ms: float = 0.0


def grasp_ready_decision(plausible: bool, n_feasible: int, verify_score: float | None,
                         min_verify_score: float) -> tuple[bool, str]:
    """The grasp-ready flag of a part and the reason when it is not.

    ``verify_score`` None = verification disabled (not required)."""
    if verify_score is not None and verify_score < min_verify_score:
        return False, f"verification score {verify_score:.2f} < {min_verify_score:.2f}"
    if not plausible:
        return False, "pose implausible (penetrates the scene)"
    if n_feasible <= 0:
        return False, "no feasible grasp"
    return True, ""


@lru_cache(maxsize=64)
def _box_face_points_cached(size: tuple[float, float, float], spacing: float) -> np.ndarray:
    return _box_face_points(np.array(size), spacing)


def _box_face_points(size: np.ndarray, spacing: float) -> np.ndarray:
    """(P, 3) points on the 6 faces of a box of ``size`` centred at the origin."""
    h = np.asarray(size, float) / 2
    ax = [np.linspace(-h[i], h[i], max(2, int(np.ceil(2 * h[i] / spacing)) + 1)) for i in range(3)]
    pts = []
    for i in range(3):
        j, k = [a for a in range(3) if a != i]
        A, B = np.meshgrid(ax[j], ax[k], indexing="ij")
        for s in (-h[i], h[i]):
            P = np.zeros((A.size, 3))
            P[:, i] = s
            P[:, j] = A.ravel()
            P[:, k] = B.ravel()
            pts.append(P)
    return np.concatenate(pts)


_SCENE_KW = set(inspect.signature(CollisionScene.__init__).parameters) - {"self", "cell", "parts", "frame"}


class GraspFilter:
    """Pose plausibility + grasp filtering/ranking for the posed parts of a frame.

    Args:
        gripper: gripper geometry (default: the cell's, else ``GripperGeometry()``).
        margin: extra jaw opening beyond the grasp width (m).
        clearance_cap: clearances are capped here (m) for ranking.
        w_clearance, w_angle, w_score: ranking weights.
        penetration_tol / part_penetration_tol: plausibility tolerances (m), see scene.
        max_grasps: grasps reported per part.
        max_free_grasps: check lazily (see ``filter_grasps``' ``max_free``): stop checking a
            part's ranked grasps once its best ``min(max_grasps, max_free_grasps)`` feasible
            ones are certain and report those (exactly the first of the full ranked list),
            part by part. None: check every grasp, every part's in one batch (``filter_parts``;
            faster on crowded bins, where most parts have few feasible grasps).
        check_grasps / check_plausibility: switch the two checks.
        min_verify_score: verification threshold of the grasp-ready decision.
        occupancy_spacing_m: spacing of the points sampled on gripper boxes for the
            occluded-space test; occupancy_min_points: how many must be behind to reject.
        **scene_kw: passed to :class:`CollisionScene` (surface_spacing_m, mask_dilate_px, ...).
    """

    def __init__(self, gripper: GripperGeometry | None = None, *, margin: float = 0.01,
                 clearance_cap: float = 0.02, w_clearance: float = 0.4, w_angle: float = 0.3,
                 w_score: float = 0.3, penetration_tol: float = 0.005, part_penetration_tol: float | None = None,
                 max_grasps: int = 5, max_free_grasps: int | None = None, check_grasps: bool = True,
                 check_plausibility: bool = True, min_verify_score: float = 0.75, occupancy_spacing_m: float = 0.005,
                 occupancy_min_points: int = 3, safety_margin_m: float = 0.002,
                 target_margin_m: float | None = None, **scene_kw) -> None:
        unknown = set(scene_kw) - _SCENE_KW
        if unknown:
            raise ConfigError(f"GraspFilter: unknown parameters {sorted(unknown)}; scene parameters are "
                              f"{sorted(_SCENE_KW)}")
        if margin < 0 or clearance_cap <= 0 or penetration_tol < 0:
            raise ConfigError("GraspFilter: margin >= 0, clearance_cap > 0, penetration_tol >= 0 (metres)")
        self.gripper = gripper
        self.margin = float(margin)
        self.clearance_cap = float(clearance_cap)
        self.w = (float(w_clearance), float(w_angle), float(w_score))
        self.penetration_tol = float(penetration_tol)
        self.part_penetration_tol = part_penetration_tol
        self.max_grasps = int(max_grasps)
        if max_free_grasps is not None and (isinstance(max_free_grasps, bool) or not isinstance(
                max_free_grasps, (int, np.integer)) or max_free_grasps < 1):
            raise ConfigError(f"GraspFilter: max_free_grasps is a count >= 1 or None, got {max_free_grasps!r}")
        self.max_free_grasps = None if max_free_grasps is None else int(max_free_grasps)
        self.check_grasps = bool(check_grasps)
        self.check_plausibility = bool(check_plausibility)
        self.min_verify_score = float(min_verify_score)
        self.occupancy_spacing_m = float(occupancy_spacing_m)
        self.occupancy_min_points = int(occupancy_min_points)
        self.safety_margin_m = float(safety_margin_m)
        self.target_margin_m = self.safety_margin_m if target_margin_m is None else float(target_margin_m)
        self.scene_kw = scene_kw
        # fcl objects reused by ``check`` (python-fcl leaks ~31 bytes per object it frees):
        # the scene's static and part objects, and the gripper boxes of one part's grasps.
        self._scene_pool = FclPool()
        self._grip_pool = FclPool()

    # -- pipeline entry ----------------------------------------------------------------------
    def build_scene(self, frame: Frame | None, hypotheses: list[Hypothesis], library: ObjectLibrary,
                    cell: Cell | None, instances: list[Instance] | None = None, pool: FclPool | None = None
                    ) -> tuple[CollisionScene, list[str]]:
        """The CollisionScene of the posed hypotheses (one per instance) and their scene names
        (its fcl objects from ``pool`` when given, see CollisionScene)."""
        masks = {i.instance_id: i.mask for i in (instances or [])}
        parts, names = [], []
        for k, h in enumerate(hypotheses):
            n = f"{h.obj_id}#{h.instance_id}"
            if n in names:
                n = f"{n}.{k}"
            names.append(n)
            parts.append(ScenePart(n, library[h.obj_id], h.T_cam_obj, masks.get(h.instance_id)))
        return CollisionScene(cell, parts, frame, pool=pool, **self.scene_kw), names

    def check(self, frame: Frame | None, hypotheses: list[Hypothesis], library: ObjectLibrary,
              cell: Cell | None, instances: list[Instance] | None = None,
              grasp_parts: list[bool] | None = None) -> list[GraspReport]:
        """One GraspReport per hypothesis (one chosen hypothesis per instance expected: every
        hypothesis is a part in the scene). ``grasp_parts``: per hypothesis, whether its grasps
        are checked (None: all); a part whose are not gets its collision check only, no
        grasps and a note (it is every other part's obstacle as before)."""
        if not hypotheses:
            return []
        t0 = time.perf_counter()
        self._scene_pool.reset()  # the previous call's scene is gone
        scene, names = self.build_scene(frame, hypotheses, library, cell, instances, pool=self._scene_pool)
        t_scene = (time.perf_counter() - t0) * 1e3 / max(1, len(names))
        gripper = self._gripper(cell)
        checked = [True] * len(names) if grasp_parts is None else [bool(c) for c in grasp_parts]
        if len(checked) != len(names):
            raise InputError(f"grasp_parts has {len(checked)} entries for {len(names)} hypotheses")
        filtered, t_filter = None, 0.0
        if self.check_grasps and self.max_free_grasps is None:  # every part's grasps in one batch
            t1 = time.perf_counter()
            filtered = self.filter_parts(scene, [n for n, c in zip(names, checked) if c], gripper,
                                         top_k=self.max_grasps)
            t_filter = (time.perf_counter() - t1) * 1e3 / max(1, len(names))
        out = []
        for h, n, c in zip(hypotheses, names, checked):
            rep = self.evaluate(scene, n, gripper, None if filtered is None else filtered.get(n), grasps=c)
            rep.obj_id, rep.instance_id = h.obj_id, h.instance_id
            rep.time_ms += t_scene + t_filter
            out.append(rep)
        return out

    def _gripper(self, cell: Cell | None) -> GripperGeometry:
        if self.gripper is not None:
            return self.gripper
        return cell.gripper if cell is not None else GripperGeometry()

    # -- one part ------------------------------------------------------------------------------
    def evaluate(self, scene: CollisionScene, name: str, gripper: GripperGeometry | None = None,
                 filtered: tuple[np.ndarray, list[Grasp], dict[str, int]] | None = None,
                 grasps: bool = True) -> GraspReport:
        """Plausibility and filtered, ranked grasps of scene part ``name`` (``filtered``: its
        ``filter_grasps`` result when already computed, e.g. by ``filter_parts``; ``grasps``
        False: plausibility only, a note instead of grasps)."""
        t0 = time.perf_counter()
        g = gripper or self._gripper(scene.cell)
        part = scene.parts[name]
        rep = GraspReport(name, part.model.name, -1, notes=list(scene.notes))
        if self.check_plausibility:
            pl = scene.plausibility(name, self.penetration_tol, self.part_penetration_tol)
            rep.plausibility, rep.plausible, rep.penetration_m = pl, pl.plausible, pl.penetration_m
            rep.notes += pl.notes
        if self.check_grasps and not grasps:
            rep.notes.append("grasps not checked: the verification score rules out grasp-ready")
        elif self.check_grasps:
            feas, ranked, rejected = filtered if filtered is not None else self.filter_grasps(
                scene, name, g, top_k=self.max_grasps, max_free=self.max_free_grasps)
            rep.feasible, rep.rejected = feas, rejected
            rep.n_grasps, rep.n_feasible = int(len(feas)), int(feas.sum())
            rep.n_unchecked = rep.n_grasps - rep.n_feasible - sum(rejected.values())
            rep.grasps = ranked
            if rep.n_grasps == 0:
                rep.notes.append(f"object {part.model.name!r} has no grasps in its grasp set")
            elif rep.n_feasible == 0:
                rep.notes.append("no feasible grasp: " + ", ".join(f"{k} {v}" for k, v in rejected.items() if v))
        rep.time_ms = (time.perf_counter() - t0) * 1e3
        return rep

    def grasp_ready(self, report: GraspReport, verify: VerifyScores | float | None) -> bool:
        """The grasp-ready flag (see :func:`grasp_ready_decision`)."""
        s = verify.score if isinstance(verify, VerifyScores) else verify
        return grasp_ready_decision(report.plausible, report.n_feasible, s, self.min_verify_score)[0]

    def gripper_collides(self, scene: CollisionScene, T_cam_tcp: np.ndarray, opening: float,
                         gripper: GripperGeometry | None = None, exclude: str | None = None) -> bool:
        """Whether the gripper opened to ``opening`` (m) with its TCP at ``T_cam_tcp`` (4x4)
        touches anything in ``scene`` (static boxes, surface, every part but ``exclude``,
        boxes wholly inside a part) - exact geometry, no safety margin, no cone test."""
        g = gripper or self._gripper(scene.cell)
        T = np.asarray(T_cam_tcp, float)
        mgr = scene.manager(exclude=exclude)
        for _, o in _gripper_fcl_batch(g, (scene.T_world_cam @ T)[None], np.array([opening]))[0]:
            data = fcl.CollisionData(fcl.CollisionRequest())  # fresh per query
            mgr.collide(o, data, fcl.defaultCollisionCallback)
            if data.result.is_collision:
                return True
        centres = _box_centres(g, T[None], np.array([opening]))[0]
        return bool(scene.inside_parts(centres, exclude=exclude).any())

    def filter_grasps(self, scene: CollisionScene, name: str, g: GripperGeometry, top_k: int | None = None,
                      max_free: int | None = None) -> tuple[np.ndarray, list[Grasp], dict[str, int]]:
        """(feasible (G,) bool, the ``top_k`` best feasible Grasps ranked best first (all when
        None), rejection counts by reason) for part ``name``: the tests of ``filter_parts`` on
        a batch of this part's grasps alone.

        ``max_free``: check lazily, returning the best ``min(top_k, max_free)`` feasible grasps,
        exactly the first of the full ranked list. The grasps past the cone test are checked in
        the ranking's visiting order (score with clearance at its cap), the first
        ``LAZY_FIRST_BATCH`` of them, then the rest unless no unchecked grasp can rank among them; the
        unchecked ones are False in ``feasible`` and in no rejection count. A part with fewer
        feasible grasps than that is checked in full. (Rotations of mixed validity, see
        ``quat_wxyz``, are checked in one batch as without ``max_free``: a batch's quaternions
        depend on its validity test.)"""
        rows = _GraspRows(self, scene, [name], g)
        cand = rows.cand
        if max_free is None or cand.size <= LAZY_FIRST_BATCH or not rows.uniform(cand):
            return rows.results(rows.check(cand), top_k)[name]

        # one part, at offset 0: its rows are its grasp indices
        k = max(1, int(max_free)) if top_k is None else max(1, min(int(top_k), int(max_free)))
        cap = self.clearance_cap
        base, upper = self._bounds(scene.parts[name].model.grasps, g, rows.angle, cand)
        order = np.argsort(-upper, kind="stable")      # positions in cand, visiting order
        checked = np.zeros(len(rows.alive), bool)
        done: list[tuple[float, int, float]] = []     # (rank score, grasp index, clearance)
        start, size, settled = 0, LAZY_FIRST_BATCH, False
        while start < order.size and not settled:
            if len(done) >= k and sorted(s for s, _, _ in done)[-k] >= upper[order[start]]:
                break  # no unchecked grasp can enter the top k
            batch = order[start:start + size]
            idx = np.sort(cand[batch])
            ranked = rows.check(idx)
            checked[idx] = True
            for j in batch:  # the branch and bound of ``_rank``, over this batch's feasible grasps
                i = int(cand[j])
                if not rows.alive[i]:
                    continue
                if len(done) >= k and sorted(s for s, _, _ in done)[-k] >= upper[j]:
                    settled = True
                    break
                c = ranked.clearance(i, cap)
                done.append((float(base[j] + self.w[0] * c / cap), i, c))
            start, size = start + size, order.size
        feasible = rows.alive & checked
        return feasible, self._grasps(scene, rows.T_cam_tcp, rows.openings, rows.angle, done, k), rows.rejected[name]

    def filter_parts(self, scene: CollisionScene, names: list[str], g: GripperGeometry, top_k: int | None = None
                     ) -> dict[str, tuple[np.ndarray, list[Grasp], dict[str, int]]]:
        """``filter_grasps(scene, name, g, top_k)`` of every part in ``names``, the same results,
        with the tests vectorised over the grasps of all the parts at once (see ``_GraspRows``):
        one batch per frame instead of one per part."""
        rows = _GraspRows(self, scene, names, g)
        return rows.results(rows.check(rows.cand), top_k)

    def _bounds(self, gs, g: GripperGeometry, angle: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rank score without the clearance term, its upper bound with clearance at its cap),
        (len(idx),) each, of grasps ``idx``."""
        sc = np.asarray(gs.scores, float)[idx] if len(gs.scores) else np.zeros(idx.size)
        base = self.w[1] * (1.0 - angle[idx] / max(g.max_approach_angle, 1e-9)) + self.w[2] * sc
        return base, base + self.w[0]

    def _rank(self, scene: CollisionScene, name: str, g: GripperGeometry, T_cam_tcp: np.ndarray,
              openings: np.ndarray, angle: np.ndarray, boxes: "_RankedBoxes",
              feasible: np.ndarray, top_k: int | None) -> list[Grasp]:
        """The ``top_k`` best feasible grasps, exactly ranked, best first. Branch and bound:
        candidates are visited by their score with clearance at its cap (an upper bound) and
        fcl distances are computed only until no remaining candidate can enter the top k."""
        gs = scene.parts[name].model.grasps
        idx = np.nonzero(feasible)[0]
        if idx.size == 0:
            return []
        k = idx.size if top_k is None else max(1, int(top_k))
        cap = self.clearance_cap
        base, upper = self._bounds(gs, g, angle, idx)
        done: list[tuple[float, int, float]] = []   # (rank score, grasp index, clearance)
        for j in np.argsort(-upper, kind="stable"):
            if len(done) >= k and sorted(s for s, _, _ in done)[-k] >= upper[j]:
                break
            c = boxes.clearance(int(idx[j]), cap)
            done.append((float(base[j] + self.w[0] * c / cap), int(idx[j]), c))
        return self._grasps(scene, T_cam_tcp, openings, angle, done, k)

    @staticmethod
    def _grasps(scene: CollisionScene, T_cam_tcp: np.ndarray, openings: np.ndarray, angle: np.ndarray,
                done: list[tuple[float, int, float]], k: int) -> list[Grasp]:
        """The best ``k`` of the visited (rank score, grasp index, clearance), best first (ties
        in visiting order)."""
        done = sorted(done, key=lambda x: -x[0])
        out = []
        for rank, i, c in done[:k]:
            T_base_tcp = None if scene.T_base_cam is None else scene.T_base_cam @ T_cam_tcp[i]
            out.append(Grasp(T_cam_tcp=T_cam_tcp[i].copy(), T_base_tcp=T_base_tcp, width=float(openings[i]),
                             clearance=float(c), approach_angle=float(angle[i]), score=rank, grasp_index=i))
        return out

    # -- helpers ---------------------------------------------------------------------------------
    @staticmethod
    def _approach_angles(T_cam_tcp: np.ndarray, T_base_cam: np.ndarray | None, g: GripperGeometry) -> np.ndarray:
        a = T_cam_tcp[:, :3, 2]
        if T_base_cam is not None:
            a = a @ T_base_cam[:3, :3].T
            d = np.asarray(g.approach_dir_base, float)
        else:  # no hand-eye: approach along the camera's viewing direction
            d = np.array([0.0, 0.0, 1.0])
        d = d / np.linalg.norm(d)
        return np.arccos(np.clip(a @ d / np.linalg.norm(a, axis=1), -1.0, 1.0))

    def _gripper_points(self, g: GripperGeometry, T_cam_tcp: np.ndarray, openings: np.ndarray,
                        inflate: float = 0.0) -> np.ndarray:
        """(n, P, 3) camera-frame points on the gripper boxes (grown by ``inflate`` m) of each grasp."""
        boxes = gripper_boxes(g, 0.0)
        tpl = [_box_face_points_cached(tuple(float(x) + 2 * inflate for x in s), self.occupancy_spacing_m)
               for _, s, _ in boxes]
        n = len(T_cam_tcp)
        Ptcp = np.empty((n, sum(len(P) for P in tpl), 3))
        o = 0
        for (bname, _, c), P in zip(boxes, tpl):
            sl = Ptcp[:, o:o + len(P)]
            if bname.startswith("finger"):
                C = np.broadcast_to(c, (n, 3)).copy()
                C[:, 0] = np.sign(c[0]) * (openings / 2 + g.finger_size[0] / 2)
                np.add(P[None], C[:, None, :], out=sl)
            else:  # the palm does not move with the opening: the same points in every grasp
                sl[:] = P + c
            o += len(P)
        return Ptcp @ np.swapaxes(T_cam_tcp[:, :3, :3], 1, 2) + T_cam_tcp[:, None, :3, 3]


def _box_centres(g: GripperGeometry, T_ref_tcp: np.ndarray, openings: np.ndarray) -> np.ndarray:
    """(n, 3, 3) centres of palm, left and right finger (frame ref) of n grasps."""
    c = np.stack([c for _, _, c in gripper_boxes(g, 0.0)])  # (3, 3) TCP frame at zero opening
    C = np.broadcast_to(c, (len(openings), 3, 3)).copy()
    half = np.asarray(openings) / 2 + g.finger_size[0] / 2
    C[:, 1, 0] = -half
    C[:, 2, 0] = half
    return np.einsum("nij,nbj->nbi", T_ref_tcp[:, :3, :3], C) + T_ref_tcp[:, None, :3, 3]


def _gripper_fcl_batch(g: GripperGeometry, T_ref_tcp: np.ndarray, openings: np.ndarray, inflate: float = 0.0,
                       pool: FclPool | None = None) -> list[list[tuple[fcl.Box, fcl.CollisionObject]]]:
    """The boxes of ``gripper.gripper_boxes`` (same geometry as ``gripper_objects``), grown by
    ``inflate`` (m) on every side, for n grasps, each as (geometry, object): the geometry's id
    names it in fcl contacts. Rotations go in as quaternions (python-fcl converts matrices
    slowly). ``pool``: take the objects from it (distinct objects within one pool reset)."""
    sizes = [np.asarray(s, float) + 2 * inflate for _, s, _ in gripper_boxes(g, 0.0)]
    centres = _box_centres(g, T_ref_tcp, openings)
    quats = quat_wxyz(T_ref_tcp[:, :3, :3])
    out = []
    for q, cs in zip(quats, centres):
        row = []
        for size, c in zip(sizes, cs):
            row.append(box_object(size, fcl.Transform(q, c), pool))
        out.append(row)
    return out


# python-fcl copies the nearest points and objects into the result it is given when the
# distance is below the result's; one whose minimum is -inf is never written to.
_NO_RESULT = fcl.DistanceResult(-np.inf)
# Slack (m) of the vectorised broad phases: far wider than fcl's narrow-phase tolerances, so
# no pair fcl would find touching (or nearer than the running clearance) is left out.
BROAD_PHASE_PAD_M = 1e-4


def _scene_hits(boxes: "_GripperBoxes", near: np.ndarray, obbs: tuple, objs: list, sm: float,
                req: "fcl.CollisionRequest") -> np.ndarray:
    """(n,) bool: which of the n grasps of ``boxes`` (grown by ``sm`` m) hit a scene object.
    ``near`` (n, boxes, objects) are the pairs whose world bounds overlap; oriented boxes
    (``obbs``: centres, rotations, half-sizes, static flags) settle most of them without fcl:
    separated beyond the pad (no contact) or, for a static object, overlapping beyond it on
    every axis (a box-box intersection); fcl's narrow phase decides the rest."""
    # the static boxes first: the grasps they hit need no test against anything else
    exact = near & obbs[3][None, None]
    sep = boxes.separation(sm, *obbs[:3], exact)
    hit = (exact & (sep < -BROAD_PHASE_PAD_M)).any(axis=(1, 2))
    rest = near & ~obbs[3][None, None] & ~hit[:, None, None]
    sep = np.where(exact, sep, boxes.separation(sm, *obbs[:3], rest))
    near &= sep <= BROAD_PHASE_PAD_M
    todo = np.nonzero(near.any(axis=(1, 2)) & ~hit)[0]
    # one scipy call for the grasps this and the later stages may make fcl boxes of: those
    # not already hit (the SVD of scipy's orthogonalisation costs ~6 us per rotation)
    boxes.prepare(np.nonzero(~hit)[0])
    for k in todo:
        for b, m in zip(*np.nonzero(near[k])):
            res = fcl.CollisionResult()
            fcl.collide(objs[m], boxes.obj(k, b, sm), req, res)
            if res.is_collision and res.contacts:
                hit[k] = True
                break
    return hit


def _overlapping(lo: np.ndarray, hi: np.ndarray, o_lo: np.ndarray, o_hi: np.ndarray) -> np.ndarray:
    """(n, B, M) bool: box bounds lo, hi (n, B, 3) overlap object bounds o_lo, o_hi (M, 3),
    within BROAD_PHASE_PAD_M."""
    p = BROAD_PHASE_PAD_M
    return np.all((lo[:, :, None] <= o_hi[None, None] + p) & (hi[:, :, None] >= o_lo[None, None] - p), axis=-1)


def obb_separation(ca: np.ndarray, Ra: np.ndarray, ha: np.ndarray,
                   cb: np.ndarray, Rb: np.ndarray, hb: np.ndarray) -> np.ndarray:
    """Largest gap (m) between the projections of oriented boxes A and B on the separating-axis
    test's 15 axes (each box's 3 face normals, the 9 cross products of their edges; unit
    length, near-parallel edge pairs left out): > 0 = separated by a plane, and then a lower
    bound of their distance; < 0 = overlapping along every axis by at least its magnitude
    (for two boxes that is intersection). Centres c (..., 3), rotations R (..., 3, 3) box ->
    world, half sizes h (..., 3), broadcast against each other (Gottschalk et al., OBBTree,
    SIGGRAPH 1996)."""
    Rat = np.swapaxes(Ra, -1, -2)
    C = Rat @ Rb                                                           # B's axes in A's frame
    t = (Rat @ (cb - ca)[..., None])[..., 0]                               # centre offset in A
    aC = np.abs(C)
    ha, hb = np.asarray(ha, float), np.asarray(hb, float)
    face_a = np.abs(t) - ha - (aC @ hb[..., None])[..., 0]                 # A's axes (..., 3)
    face_b = (np.abs((np.swapaxes(C, -1, -2) @ t[..., None])[..., 0])
              - (np.swapaxes(aC, -1, -2) @ ha[..., None])[..., 0] - hb)     # B's axes
    i1, i2 = [1, 2, 0], [2, 0, 1]                                          # (i + 1, i + 2) mod 3
    # A_i x B_j for all 9 (i, j) at once, as (..., 3, 3) arrays indexed [i, j]
    g = (np.abs(t[..., i2, None] * C[..., i1, :] - t[..., i1, None] * C[..., i2, :])
         - ha[..., i1, None] * aC[..., i2, :] - ha[..., i2, None] * aC[..., i1, :]
         - hb[..., None, i1] * aC[..., :, i2] - hb[..., None, i2] * aC[..., :, i1])
    n = np.sqrt(np.maximum(1.0 - C * C, 0.0))                              # |A_i x B_j|
    ok = n > 1e-6
    cross = np.where(ok, g / np.where(ok, n, 1.0), -np.inf).max(axis=(-2, -1))
    return np.maximum(np.maximum(face_a.max(axis=-1), face_b.max(axis=-1)), cross)


class _Quats:
    """Quaternions of G rotations ``R`` (G, 3, 3) as ``quat_wxyz`` gives them in batches of
    some of them (a row's quaternion depends only on the batch's validity test), each
    computed once per (row, test outcome), when first asked for. ``rows``: the only rows
    batches will take (default all); the validity test runs on those alone (row by row)."""

    def __init__(self, R: np.ndarray, rows: np.ndarray | None = None) -> None:
        self.R = R
        if rows is None:
            self.ok = rotations_valid(R)
        else:
            self.ok = np.zeros(len(R), bool)
            self.ok[rows] = rotations_valid(R[rows])
        self.q = {flag: np.zeros((len(R), 4)) for flag in (True, False)}
        self.has = {flag: np.zeros(len(R), bool) for flag in (True, False)}

    def batch(self, rows: np.ndarray) -> tuple["_Quats", np.ndarray, bool]:
        """(self, rows, the validity test of the batch ``R[rows]``)."""
        return self, np.asarray(rows, int), bool(self.ok[rows].all())

    def get(self, rows: np.ndarray, flag: bool) -> np.ndarray:
        """(len(rows), 4) quaternions of ``R[rows]`` in a batch whose test came out ``flag``."""
        need = rows[~self.has[flag][rows]]
        if need.size:
            self.q[flag][need] = quat_wxyz_as(self.R[need], flag)
            self.has[flag][need] = True
        return self.q[flag][rows]


class _GripperBoxes:
    """The gripper boxes of n grasps (TCP poses ``T_ref_tcp`` (n, 4, 4), ``openings`` (n,) m):
    their axis-aligned bounds, and their fcl objects made on demand (from ``pool`` when
    given), the same objects ``_gripper_fcl_batch`` makes for the batch. ``quats``: (a
    ``_Quats`` of the grasps' rotations, the rows of this batch in it, the batch's validity
    test, or (n,) bool: each row's own), the quaternions ``quat_wxyz`` gives the batch,
    computed on ``prepare`` or for the first fcl object of a grasp (default: from
    ``T_ref_tcp``)."""

    def __init__(self, g: GripperGeometry, T_ref_tcp: np.ndarray, openings: np.ndarray,
                 pool: FclPool | None, quats: tuple["_Quats", np.ndarray, bool] | None = None) -> None:
        self.sizes = np.stack([np.asarray(s, float) for _, s, _ in gripper_boxes(g, 0.0)])  # (B, 3)
        self.R = T_ref_tcp[:, :3, :3]
        self.centres = _box_centres(g, T_ref_tcp, openings)  # (n, B, 3)
        n = len(openings)
        if quats is None:
            q = _Quats(self.R)
            quats = q.batch(np.arange(n))
        self._q, self._rows, self.valid = quats
        self.quats = np.zeros((n, 4))
        self._has_q = np.zeros(n, bool)
        self.pool = pool
        self._objs: dict[tuple[int, int, float], fcl.CollisionObject] = {}
        self._bounds: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self._size: dict[tuple[int, float], tuple[float, float, float]] = {}

    def prepare(self, rows: np.ndarray) -> None:
        """Compute the quaternions of grasps ``rows`` (one scipy call for all of them, one per
        validity outcome when the rows carry their own)."""
        rows = np.asarray(rows, int)
        rows = rows[~self._has_q[rows]]
        if rows.size:
            if isinstance(self.valid, np.ndarray):
                for flag in (True, False):
                    r = rows[self.valid[rows] == flag]
                    if r.size:
                        self.quats[r] = self._q.get(self._rows[r], flag)
            else:
                self.quats[rows] = self._q.get(self._rows[rows], self.valid)
            self._has_q[rows] = True

    def bounds(self, inflate: float) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) (n, B, 3) bounds of the boxes grown by ``inflate`` m on every side."""
        if inflate not in self._bounds:
            h = np.einsum("nij,bj->nbi", np.abs(self.R), (self.sizes + 2 * inflate) / 2)
            self._bounds[inflate] = (self.centres - h, self.centres + h)
        return self._bounds[inflate]

    def separation(self, inflate: float, c: np.ndarray, R: np.ndarray, h: np.ndarray,
                   pairs: np.ndarray | None = None) -> np.ndarray:
        """(n, B, M) ``obb_separation`` of the boxes grown by ``inflate`` m and M oriented
        boxes (centres c (M, 3), rotations R (M, 3, 3), half sizes h (M, 3)); only where
        ``pairs`` (n, B, M) bool is set when given (+inf elsewhere)."""
        out = np.full((len(self.R), len(self.sizes), len(c)), np.inf)
        k, b, m = np.nonzero(np.ones(out.shape, bool) if pairs is None else pairs)
        if k.size:
            out[k, b, m] = obb_separation(self.centres[k, b], self.R[k], self.sizes[b] / 2 + inflate, c[m], R[m], h[m])
        return out

    def obj(self, k: int, b: int, inflate: float) -> fcl.CollisionObject:
        """fcl object of box ``b`` of grasp ``k`` grown by ``inflate`` m (made once)."""
        key = (k, b, inflate)
        o = self._objs.get(key)
        if o is None:
            size = self._size.get((b, inflate))
            if size is None:
                size = self._size[(b, inflate)] = tuple(float(x) for x in self.sizes[b] + 2 * inflate)
            if not self._has_q[k]:
                self.prepare(np.array([k]))
            o = box_object(size, fcl.Transform(self.quats[k], self.centres[k, b]), self.pool)[1]
            self._objs[key] = o
        return o


class _Offset:
    """A part's view of the rows of a ``_RankedBoxes`` of several parts: its grasp i is row
    ``offset + i``."""

    def __init__(self, ranked: "_RankedBoxes", offset: int) -> None:
        self.ranked, self.offset = ranked, int(offset)

    def clearance(self, grasp: int, cap: float) -> float:
        return self.ranked.clearance(self.offset + int(grasp), cap)


class _RankedBoxes:
    """Clearances of the exact gripper boxes of the grasps in ``boxes`` (``pos``: grasp index
    -> row) to the scene objects ``objs`` with world bounds ``lo``, ``hi`` (M, 3) and oriented
    bounding boxes ``obbs`` (centres, rotations, half sizes: ``CollisionScene.world_obbs``)."""

    def __init__(self, boxes: _GripperBoxes, pos: dict[int, int], objs: list, lo: np.ndarray, hi: np.ndarray,
                 obbs: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None, skip: np.ndarray | None = None,
                 hulls: list | None = None) -> None:
        self.boxes, self.pos, self.objs, self.lo, self.hi = boxes, pos, objs, lo, hi
        self.hulls = hulls  # per object, (its enclosing planes, its hull's fcl object) (None: not a part)
        self.obbs = obbs
        self.skip = skip  # (n,) per row, an object it is not measured against (its own part)
        self._lower: np.ndarray | None = None  # (n, boxes x objects) lower bounds, less the pad
        self._order: np.ndarray | None = None  # each row's (box, object) pairs, nearest bounds first
        self._cap = 0.0  # the cap of the bounds made
        self.req = fcl.DistanceRequest(gjk_solver_type=fcl.GJKSolverType.GST_INDEP)  # ~10x faster box-box

    def _bounds(self, cap: float) -> None:
        """The lower bounds of every grasp of the batch at once (one vectorised pass), for
        clearances capped at ``cap``: the oriented boxes' gap is measured only for the pairs
        whose axis-aligned gap is under the cap (the others come after every pair a capped
        search visits, whichever bound they hold)."""
        lo, hi = self.boxes.bounds(0.0)
        gap = np.maximum(np.maximum(self.lo[None, None] - hi[:, :, None], lo[:, :, None] - self.hi[None, None]), 0.0)
        lower = np.sqrt((gap ** 2).sum(axis=3))  # (n, boxes, objects)
        rows = np.arange(len(lower))
        bound = np.ones(lower.shape, bool)  # the (row, box, object) pairs measured
        if self.skip is not None:  # never visited (last in each row's order, beyond any cap)
            bound[rows, :, self.skip] = False
            lower[~bound] = np.inf
        if self.obbs is not None:
            near = bound & (lower - BROAD_PHASE_PAD_M < cap)
            lower = np.maximum(lower, self.boxes.separation(0.0, *self.obbs, near))
            self.boxes.prepare(rows)
        self._lower = (lower - BROAD_PHASE_PAD_M).reshape(len(lower), -1)
        self._order = np.argsort(self._lower, axis=1, kind="stable")
        self._cap = float(cap)

    def clearance(self, grasp: int, cap: float) -> float:
        """Smallest fcl distance (m) of grasp ``grasp``'s boxes to the scene, capped at ``cap``.
        Objects are visited nearest bounds first; one whose bounds are at least the running
        minimum away cannot lower it (bounds distances - the axis-aligned boxes' distance and
        the oriented boxes' separating-axis gap - are lower bounds, less the pad)."""
        if not self.objs:
            return cap
        k = self.pos[grasp]
        if self._lower is None or cap > self._cap:
            self._bounds(cap)
        lower = self._lower[k]
        n_obj = len(self.objs)
        hulls = self.hulls
        best = cap
        for j in self._order[k]:
            if lower[j] >= best:
                break
            b, m = divmod(int(j), n_obj)
            hull = None if hulls is None else hulls[m]
            if hull is not None and hull[0] is not None:
                # the box's gap to the planes enclosing a part (its hull's faces) bounds its
                # distance to the mesh (a BVH traversal, ~150 us) from below, in ~15 us
                N, off = hull[0]
                gap = N @ self.boxes.centres[k, b] - np.abs(N @ self.boxes.R[k]) @ (self.boxes.sizes[b] / 2) - off
                if float(gap.max()) - BROAD_PHASE_PAD_M >= best:
                    continue
            box = self.boxes.obj(k, b, 0.0)
            if hull is not None and hull[1] is not None:
                # so does the distance to its convex hull (GJK on its vertices, ~25 us)
                if fcl.distance(hull[1], box, self.req, _NO_RESULT) - BROAD_PHASE_PAD_M >= best:
                    continue
            d = fcl.distance(self.objs[m], box, self.req, _NO_RESULT)
            if d < best:
                best = max(d, 0.0)  # BVH pairs in contact report 0 or -1
                if best <= 0.0:
                    return 0.0
        return float(best)


class _GraspRows:
    """The grasps of parts ``names`` of ``scene`` as the rows of one batch (part after part,
    each part's grasps in order), for the tests of a ``GraspFilter`` with gripper ``g``: 1-2
    (width, cone) on all rows when made, 3-6 on any ascending subset of the surviving rows
    by ``check``. The tests cost mostly per batch (numpy calls, one scipy quaternion call
    per validity outcome), so ``filter_parts`` tests a frame's grasps in one. A grasp is
    tested against the scene objects but its own part (its part's column masked out), its
    own target and behind the observed depth but its own part's pixels; each part's
    quaternions take the validity test of its own rows in a batch.

    alive (N,) bool: not (yet) rejected; rejected: part -> reason -> count; cand: the rows
    past the width and cone tests; T_cam_tcp (N, 4, 4), openings (N,) m, angle (N,) rad."""

    def __init__(self, filt: GraspFilter, scene: CollisionScene, names: list[str], g: GripperGeometry) -> None:
        self.filt, self.scene, self.g, self.names = filt, scene, g, list(names)
        self.rejected = {n: {r: 0 for r in REASONS} for n in names}
        self.segs: list[tuple[str, int, int]] = []   # (name, offset, G) of the parts with grasps
        Tc, ws, angs = [], [], []
        off = 0
        for n in names:
            gs = scene.parts[n].model.grasps
            G = len(gs)
            if G == 0:
                continue
            T_cam_tcp = np.einsum("ij,gjk->gik", scene.parts[n].T_cam_obj, np.asarray(gs.T_obj_grasp, float))
            Tc.append(T_cam_tcp), ws.append(np.asarray(gs.widths, float))
            angs.append(filt._approach_angles(T_cam_tcp, scene.T_base_cam, g))
            self.segs.append((n, off, G))
            off += G
        self.alive = np.zeros(off, bool)
        self.cand = np.zeros(0, int)
        if not self.segs:
            return
        self.T_cam_tcp, widths, self.angle = (np.concatenate(x) for x in (Tc, ws, angs))
        self.owner = np.concatenate([np.full(G, p) for p, (_, _, G) in enumerate(self.segs)])  # part of each row
        self.alive[:] = True
        # 1. width, 2. cone
        self.drop((widths > g.max_opening) | (widths < g.min_opening), "width")
        self.drop(self.angle > g.max_approach_angle, "cone")
        self.openings = np.minimum(widths + filt.margin, g.max_opening)
        self.req = fcl.CollisionRequest(num_max_contacts=1, enable_contact=False)
        # A scene built by ``check`` takes pooled gripper boxes (used only within this call).
        self.pool = filt._grip_pool if scene.pool is filt._scene_pool else None
        if self.pool is not None:
            self.pool.reset()
        self.T_world_tcp = np.einsum("ij,gjk->gik", scene.T_world_cam, self.T_cam_tcp)
        self.cand = np.nonzero(self.alive)[0]
        self.quats = _Quats(self.T_world_tcp[:, :3, :3], self.cand)
        self.objs, self.lo, self.hi = scene.world_bounds()
        self.obbs = scene.world_obbs()
        col = {n: k for k, n in enumerate(scene.world_owners()) if n is not None}
        self.tcol = np.array([col[n] for n, _, _ in self.segs])  # each part's own column in the objects
        self.t_lo, self.t_hi = self.lo[self.tcol], self.hi[self.tcol]  # (P, 3) the targets' bounds
        self.t_obb = tuple(x[self.tcol] for x in self.obbs[:3])

    def hulls(self) -> list:
        """Per object of ``objs``, (its enclosing planes, its convex hull's fcl object) when it
        is a part (see ``CollisionScene.support_planes`` and ``hull_obj``), else None."""
        return [None if n is None else (self.scene.support_planes(n), self.scene.hull_obj(n))
                for n in self.scene.world_owners()]

    def drop(self, mask: np.ndarray, reason: str) -> None:
        """Reject the rows of ``mask`` (N,) bool, counting those still alive under ``reason``."""
        hit = self.alive & mask
        if hit.any():
            for p, c in enumerate(np.bincount(self.owner[hit], minlength=len(self.segs))):
                self.rejected[self.segs[p][0]][reason] += int(c)
            self.alive[mask] = False

    def uniform(self, rows: np.ndarray) -> bool:
        """Whether the rotations of ``rows`` are all valid or all not (see ``quat_wxyz``)."""
        ok = self.quats.ok[rows]
        return bool(ok.all() or not ok.any())

    def _flags(self, rows: np.ndarray) -> np.ndarray:
        """Per row, the validity test of its part's batch among ``rows``."""
        own = self.owner[rows]
        f = np.ones(len(self.segs), bool)
        f[own[~self.quats.ok[rows]]] = False
        return f[own]

    def check(self, idx: np.ndarray) -> _RankedBoxes | None:
        """Tests 3-6 on rows ``idx`` (ascending, alive); the survivors stay alive. Returns the
        clearances of the rows past test 4 for the ranking (None when no part has grasps)."""
        if not self.segs:
            return None
        scene, g, f, alive = self.scene, self.g, self.filt, self.alive
        sm = f.safety_margin_m
        # 3. the scene without the target, boxes grown by the safety margin: fcl's narrow
        #    phase on the (box, scene object) pairs whose world bounds overlap
        boxes = _GripperBoxes(g, self.T_world_tcp[idx], self.openings[idx], self.pool,
                              (self.quats, idx, self._flags(idx)))
        near = _overlapping(*boxes.bounds(sm), self.lo, self.hi)  # (n, boxes, objects)
        near[np.arange(idx.size), :, self.tcol[self.owner[idx]]] = False
        hit = np.zeros(len(alive), bool)
        hit[idx[_scene_hits(boxes, near, self.obbs, self.objs, sm, self.req)]] = True
        self.drop(hit, "collision")
        # 4. the target's own mesh, boxes grown by the target margin (a palm that only just
        #    clears the part at the estimated pose lands on it when the pose is a little off)
        idx = idx[alive[idx]]
        boxes = _GripperBoxes(g, self.T_world_tcp[idx], self.openings[idx], self.pool,
                              (self.quats, idx, self._flags(idx)))
        inflate_t = max(f.target_margin_m, 0.0)
        own = self.owner[idx]
        lo, hi = boxes.bounds(inflate_t)
        p_ = BROAD_PHASE_PAD_M
        near_t = np.all((lo <= self.t_hi[own][:, None] + p_) & (hi >= self.t_lo[own][:, None] - p_), axis=-1)
        pairs = np.zeros(near_t.shape + (len(self.segs),), bool)  # (n, boxes, parts): each row's own
        pairs[np.arange(idx.size), :, own] = near_t
        near_t &= boxes.separation(inflate_t, *self.t_obb, pairs)[np.arange(idx.size), :, own] <= p_
        bad = np.zeros(len(alive), bool)
        todo = np.nonzero(near_t.any(axis=1))[0]
        boxes.prepare(todo)
        for k in todo:
            tgt = scene.part_objs[self.segs[own[k]][0]]
            bad[idx[k]] = any(fcl.collide(tgt, boxes.obj(k, b, inflate_t), self.req, fcl.CollisionResult()) > 0
                              for b in np.nonzero(near_t[k])[0])
        self.drop(bad, "target")
        ranked = _RankedBoxes(boxes, {int(i): k for k, i in enumerate(idx)}, self.objs, self.lo, self.hi,
                              self.obbs[:3], skip=self.tcol[own], hulls=self.hulls())
        # 5. box centres inside any part mesh
        idx = idx[alive[idx]]
        if idx.size:
            centres = _box_centres(g, self.T_cam_tcp[idx], self.openings[idx])  # (n, 3 boxes, 3) camera frame
            inside = scene.inside_parts(centres.reshape(-1, 3)).reshape(len(idx), -1).any(axis=1)
            bad = np.zeros(len(alive), bool)
            bad[idx[inside]] = True
            self.drop(bad, "inside")
        # 6. camera-occluded space, behind the observed depth but the target's own pixels
        idx = idx[alive[idx]]
        if idx.size and scene.frame is not None:
            pts = f._gripper_points(g, self.T_cam_tcp[idx], self.openings[idx], inflate=sm)
            n_behind = scene.count_behind_rows(pts, [self.segs[p][0] for p in self.owner[idx]])
            bad = np.zeros(len(alive), bool)
            bad[idx[n_behind >= f.occupancy_min_points]] = True
            self.drop(bad, "occluded")
        return ranked

    def results(self, ranked: _RankedBoxes | None, top_k: int | None
                ) -> dict[str, tuple[np.ndarray, list[Grasp], dict[str, int]]]:
        """Per part: (feasible (G,) bool, its ``top_k`` best feasible grasps ranked best first,
        rejection counts), every row checked (``ranked``: ``check`` of all of ``cand``)."""
        out = {n: (np.zeros(0, bool), [], self.rejected[n]) for n in self.names}
        for n, o, G in self.segs:
            sl = slice(o, o + G)
            feasible = self.alive[sl].copy()
            out[n] = (feasible, self.filt._rank(self.scene, n, self.g, self.T_cam_tcp[sl], self.openings[sl],
                                                self.angle[sl], _Offset(ranked, o), feasible, top_k), self.rejected[n])
        return out

"""Collision scene, pose plausibility and grasp filter on rendered bin scenes (python-fcl, Open3D)."""
import numpy as np
import pytest
import trimesh

from cellpose6d.cell import default_cell
from cellpose6d.collide.grasps import GraspFilter, grasp_ready_decision
from cellpose6d.collide.scene import (CollisionScene, ScenePart, box_signed_distance, grid_surface_mesh,
                                      static_meshes)
from cellpose6d.errors import ConfigError, InputError
from cellpose6d.geometry.transforms import invert, make_pose
from cellpose6d.objects.library import build_model
from cellpose6d.objects.model import GraspSet, ObjectLibrary
from cellpose6d.render.raycast import Renderer
from cellpose6d.types import CameraIntrinsics, Frame, Hypothesis, Instance

CELL = default_cell()
K = CELL.intrinsics
T_BC = CELL.T_base_cam
EXT = (0.06, 0.04, 0.03)          # block: x 6 cm, y 4 cm, z 3 cm
Z_REST = 0.01 + EXT[2] / 2        # resting on the 1 cm bin floor (base z)


def _grasp(x_axis, z_axis, p=(0.0, 0.0, 0.0)):
    x, z = np.asarray(x_axis, float), np.asarray(z_axis, float)
    return make_pose(np.stack([x, np.cross(z, x), z], 1), p)


# g0: top-down, closing along y (4 cm); g1: top-down, closing along x (6 cm);
# g2: from the side (approach along +x, 90 deg from vertical); g3: 45 deg tilted, closing along y.
c45 = np.sqrt(0.5)
GRASPS = GraspSet(np.stack([_grasp([0, 1, 0], [0, 0, -1]), _grasp([1, 0, 0], [0, 0, -1]),
                            _grasp([0, 1, 0], [1, 0, 0]), _grasp([0, 1, 0], [c45, 0, -c45], (0, 0, 0.006))]),
                  np.array([0.04, 0.06, 0.04, 0.04]), np.array([0.9, 0.8, 0.7, 0.6]))
BLOCK = build_model("block", 1, trimesh.creation.box(EXT), n_points=600, grasps=GRASPS)
LIB = ObjectLibrary([BLOCK])


def _T(x, y, z=Z_REST):
    """T_cam_obj of a block at base (0.6 + x, y, z), axes aligned with the base."""
    return invert(T_BC) @ make_pose(np.eye(3), [0.6 + x, y, z])


def _block_with_grasps(seed, n, rot_sd, half_x, half_y, z_max):
    """(block model, (n, 4, 4) T_obj_grasp): n random near-top-down grasps (rotation vectors of
    std ``rot_sd`` rad about a top-down approach, TCPs uniform in +-half_x, +-half_y, 0..z_max m),
    random widths 1-6 cm and scores."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    R = Rotation.from_rotvec(rng.normal(0, rot_sd, (n, 3))).as_matrix() @ np.diag([1.0, -1.0, -1.0])
    p = np.stack([rng.uniform(-half_x, half_x, n), rng.uniform(-half_y, half_y, n), rng.uniform(0.0, z_max, n)], 1)
    T_obj_grasp = np.tile(np.eye(4), (n, 1, 1))
    T_obj_grasp[:, :3, :3], T_obj_grasp[:, :3, 3] = R, p
    block = build_model("block", 1, trimesh.creation.box(EXT), n_points=600,
                        grasps=GraspSet(T_obj_grasp, rng.uniform(0.01, 0.06, n), rng.uniform(0, 1, n)))
    return block, T_obj_grasp


def _frame(poses, T_base_cam=T_BC, noise=0.001, seed=0):
    out = Renderer([BLOCK.mesh] * len(poses)).render(poses, K, extra_static=static_meshes(CELL, T_BC))
    d = out.depth + np.random.default_rng(seed).normal(0, noise, out.depth.shape).astype(np.float32)
    d[out.depth == 0] = 0
    frame = Frame(depth=d.astype(np.float32), intrinsics=K, T_base_cam=T_base_cam)
    insts = [Instance(out.ids == i, ["block"], instance_id=i) for i in range(len(poses))]
    hyps = [Hypothesis("block", T, 1.0, i) for i, T in enumerate(poses)]
    return frame, insts, hyps


def _check(poses, hyps_poses=None, cell=CELL, **kw):
    frame, insts, hyps = _frame(poses)
    if hyps_poses is not None:
        hyps = [Hypothesis("block", T, 1.0, i) for i, T in enumerate(hyps_poses)]
    return GraspFilter(**kw).check(frame, hyps, LIB, cell, insts)


def test_grasp_through_bin_wall_rejected_free_one_kept():
    # 4 mm from the +x wall: the x-closing fingers reach 47 mm from the centre -> into the wall
    rep = _check([_T(0.2 - 0.03 - 0.004, 0.0)])[0]
    assert rep.plausible
    assert rep.feasible.tolist() == [True, False, False, True]
    assert rep.rejected["collision"] == 1 and rep.rejected["cone"] == 1
    # the same part in the middle of the bin: both top-down grasps are free
    rep = _check([_T(0.0, 0.0)])[0]
    assert rep.feasible[:2].all()


def test_grasp_through_neighbouring_part_rejected():
    alone = _check([_T(0.0, 0.0)])[0]
    assert alone.feasible[0]
    rep = _check([_T(0.0, 0.0), _T(0.0, 0.045)])[0]   # neighbour 5 mm away along y
    assert not rep.feasible[0] and rep.feasible[1]
    assert rep.rejected["collision"] >= 1


def test_grasp_outside_approach_cone_rejected():
    rep = _check([_T(0.0, 0.0)])[0]
    assert not rep.feasible[2] and rep.rejected["cone"] == 1
    assert rep.feasible[3]  # 45 deg < 60 deg cone
    angles = {g.grasp_index: g.approach_angle for g in rep.grasps}
    assert angles[0] == pytest.approx(0.0, abs=1e-6) and angles[3] == pytest.approx(np.pi / 4, abs=1e-6)
    narrow = CELL.gripper.__class__(max_approach_angle=np.deg2rad(30))
    rep = GraspFilter(gripper=narrow).check(*_frame([_T(0.0, 0.0)])[:1], [Hypothesis("block", _T(0, 0), 1, 0)],
                                            LIB, CELL)[0]
    assert not rep.feasible[3] and rep.rejected["cone"] == 2


def test_part_pushed_into_bin_floor_is_implausible():
    T_ok = _T(0.0, 0.0)
    T_sunk = _T(0.0, 0.0, Z_REST - 0.02)
    rep = _check([T_ok], [T_sunk])[0]
    assert not rep.plausible and rep.plausibility.static_m == pytest.approx(0.02, abs=1e-3)
    assert any("static" in n for n in rep.notes)
    ok = _check([T_ok])[0]
    assert ok.plausible and ok.penetration_m < 1e-3


def test_part_pushed_through_thin_wall_counts_full_depth():
    # 2 cm past the inner face of a 1 cm wall: a signed distance to the wall box alone would say <= 5 mm
    T = _T(0.2 - 0.03 + 0.02, 0.0)
    rep = _check([_T(0.0, 0.0)], [T])[0]
    assert not rep.plausible and rep.plausibility.static_m == pytest.approx(0.02, abs=1e-3)


def test_interpenetrating_parts_are_implausible():
    rep = _check([_T(0.0, 0.0), _T(0.0, 0.04)], [_T(0.0, 0.0), _T(0.0, 0.025)])
    assert not rep[0].plausible and rep[0].plausibility.parts_m == pytest.approx(0.015, abs=2e-3)
    ok = _check([_T(0.0, 0.0), _T(0.0, 0.045)])
    assert ok[0].plausible and ok[1].plausible


def test_ranked_grasps_carry_frames_width_and_clearance():
    rep = _check([_T(0.0, 0.0)])[0]
    scores = [g.score for g in rep.grasps]
    assert scores == sorted(scores, reverse=True) and len(rep.grasps) == rep.n_feasible == 3
    g = rep.grasps[0]
    np.testing.assert_allclose(g.T_base_tcp, T_BC @ g.T_cam_tcp, atol=1e-12)
    np.testing.assert_allclose(g.T_cam_tcp, _T(0, 0) @ GRASPS.T_obj_grasp[g.grasp_index], atol=1e-12)
    assert g.width == pytest.approx(GRASPS.widths[g.grasp_index] + 0.01)
    assert all(0.0 <= x.clearance <= 0.02 for x in rep.grasps)
    assert GraspFilter(max_grasps=1).check(*_frame([_T(0, 0)])[:1], [Hypothesis("block", _T(0, 0), 1, 0)],
                                           LIB, CELL)[0].grasps[0].grasp_index == g.grasp_index


def test_box_entirely_inside_a_part_mesh_is_caught():
    """fcl BVHs are surfaces: a gripper wholly inside a (huge) part mesh touches no triangle."""
    huge = build_model("huge", 9, trimesh.creation.box((0.5, 0.5, 0.5)), n_points=200)
    T_t = _T(0.0, 0.0)
    parts = [ScenePart("block#0", BLOCK, T_t), ScenePart("huge#1", huge, T_t)]
    scene = CollisionScene(None, parts, None)
    rep = GraspFilter().evaluate(scene, "block#0")
    assert rep.rejected["inside"] >= 1 and not rep.feasible[0]
    assert scene.inside_parts(T_t[:3, 3][None]).tolist() == [True]


def test_occluded_space_behind_observed_surface():
    frame, insts, hyps = _frame([_T(0.0, 0.0), _T(0.1, 0.0)])
    scene, names = GraspFilter().build_scene(frame, hyps, LIB, CELL, insts)
    top = _T(0.1, 0.0)[:3, 3] + np.array([0, 0, 1.0]) * 0.0   # centre of the second block
    below_floor = top + (T_BC[:3, :3].T @ np.array([0, 0, -1.0])) * 0.1  # 10 cm below, seen through nothing
    b = scene.behind_observed(np.stack([top, below_floor]))
    assert b[1] > 0.05 and b[0] > 0.0  # the block centre is 1.5 cm behind its own top face
    assert scene.behind_observed(top[None], exclude=names[1])[0] == 0.0  # not behind its own pixels


def test_behind_observed_rows_is_each_rows_own_test_in_any_order():
    """The batched test equals ``behind_observed`` row by row, whatever order the rows'
    excluded parts come in (runs of equal ones, alternating, None), points off-image included."""
    frame, insts, hyps = _frame([_T(0.0, 0.0), _T(0.1, 0.0)])
    scene, names = GraspFilter().build_scene(frame, hyps, LIB, CELL, insts)
    rng = np.random.default_rng(3)
    c = np.mean([_T(0.0, 0.0)[:3, 3], _T(0.1, 0.0)[:3, 3]], axis=0)
    pts = c + rng.uniform(-0.3, 0.3, (7, 50, 3))  # some behind, some in front, some off the image
    pts[0, :5, 2] = -0.1                          # behind the camera
    for ex in ([names[0]] * 3 + [names[1]] * 4, [names[0], names[1]] * 3 + [None],
               [None, names[1], names[1], names[0], None, names[0], names[1]]):
        got = scene.behind_observed_rows(pts, ex)
        want = np.stack([scene.behind_observed(p, exclude=e) for p, e in zip(pts, ex)])
        assert (got > 0).any() and (got == 0).any()
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(scene.count_behind_rows(pts, ex), (want > 0).sum(axis=1))
    inside = c + rng.uniform(-0.05, 0.05, (3, 40, 3))  # every point in the image (no gathers)
    np.testing.assert_array_equal(scene.count_behind_rows(inside, names[:1] * 3),
                                  (scene.behind_observed_rows(inside, names[:1] * 3) > 0).sum(axis=1))


def test_no_hand_eye_skips_static_geometry_with_note():
    frame, insts, hyps = _frame([_T(0.2 - 0.03 - 0.004, 0.0)], T_base_cam=None)
    cell = CELL.with_camera(K, None)
    rep = GraspFilter().check(frame, hyps, LIB, cell, insts)[0]
    assert any("static" in n for n in rep.notes)
    assert rep.grasps and rep.grasps[0].T_base_tcp is None
    # the wall is now only known from the depth map: the x-closing fingers still hit it
    # (its steep inner face is not triangulated, but lies in camera-occluded space)
    assert rep.feasible[0] and not rep.feasible[1]
    assert not rep.feasible[2]  # the side grasp is still outside the cone around the viewing direction


def test_surface_mesh_skips_depth_discontinuities():
    Ks = CameraIntrinsics(100.0, 100.0, 31.5, 31.5, 64, 64)
    d = np.full((64, 64), 0.8, np.float32)
    d[:, 32:] = 0.7
    V, F = grid_surface_mesh(d, Ks, np.ones_like(d, bool), stride=4)
    assert len(F) > 0
    z = V[F][:, :, 2]
    assert np.all(z.max(1) - z.min(1) < 1e-9)  # no triangle spans the 10 cm step
    keep = np.ones_like(d, bool)
    keep[:, :16] = False
    V2, F2 = grid_surface_mesh(d, Ks, keep, stride=4)
    assert len(F2) < len(F) and V2[:, 0].min() > (16 - Ks.cx) * 0.8 / Ks.fx - 1e-9


def test_box_signed_distance_is_exact():
    T = make_pose(np.eye(3), [1.0, 0, 0])
    p = np.array([[1.0, 0, 0], [1.0, 0, 0.9], [1.0, 0, 0.4], [2.0, 1.0, 0]])
    sd = box_signed_distance(p, np.array([1.0, 1.0, 1.0]), T)
    np.testing.assert_allclose(sd, [-0.5, 0.4, -0.1, np.hypot(0.5, 0.5)], atol=1e-12)


def test_grasp_ready_decision_and_bad_params():
    assert grasp_ready_decision(True, 2, 0.9, 0.3) == (True, "")
    assert not grasp_ready_decision(True, 0, 0.9, 0.3)[0]
    assert not grasp_ready_decision(False, 3, 0.9, 0.3)[0]
    assert not grasp_ready_decision(True, 3, 0.2, 0.3)[0]
    assert grasp_ready_decision(True, 1, None, 0.3)[0]
    with pytest.raises(ConfigError):
        GraspFilter(surface_spacing=0.01)


def test_without_masks_the_rendered_silhouettes_stand_in():
    """The pipeline may call check() without instances: the posed parts' rendered silhouettes
    are then removed from the observed surface, which gives the same decisions here."""
    poses = [_T(0.0, 0.0), _T(0.0, 0.045), _T(0.2 - 0.03 - 0.004, -0.08)]
    frame, insts, hyps = _frame(poses)
    gf = GraspFilter()
    with_masks = gf.check(frame, hyps, LIB, CELL, insts)
    without = gf.check(frame, hyps, LIB, CELL)
    assert [r.feasible.tolist() for r in with_masks] == [r.feasible.tolist() for r in without]
    assert gf.check(frame, [], LIB, CELL) == []


def test_reused_fcl_objects_give_a_fresh_filters_results_and_stop_growing():
    # The filter re-poses pooled fcl objects from call to call (python-fcl leaks what it frees):
    # a second scene checked by the same filter must come out as a fresh filter's, with the
    # first scene's objects re-posed rather than stale, and the pools must not grow.
    a = [_T(-0.05, 0.0), _T(0.06, 0.02)]
    b = [_T(0.0, -0.04), _T(0.09, 0.05)]
    fa, ia, ha = _frame(a)
    fb, ib, hb = _frame(b)
    reused = GraspFilter()
    reused.check(fa, ha, LIB, CELL, ia)
    sizes = [sum(len(v) for v in p._objs.values()) for p in (reused._scene_pool, reused._grip_pool)]
    got = reused.check(fb, hb, LIB, CELL, ib)
    want = GraspFilter().check(fb, hb, LIB, CELL, ib)

    def sig(reps):
        return [(r.plausible, r.penetration_m, r.feasible.tolist(),
                 [(g.grasp_index, g.clearance, g.T_cam_tcp.tobytes()) for g in r.grasps]) for r in reps]
    assert sig(got) == sig(want)
    assert sig(want) != sig(GraspFilter().check(fa, ha, LIB, CELL, ia))  # the two scenes differ
    reused.check(fa, ha, LIB, CELL, ia)
    assert [sum(len(v) for v in p._objs.values()) for p in (reused._scene_pool, reused._grip_pool)] == sizes


def test_broad_phase_keeps_every_touching_pair_and_the_nearest_distance():
    # The filter tests gripper boxes against the scene by their world bounds in numpy before
    # fcl's narrow phase: over random gripper poses around a block (neighbour, bin, observed
    # surface nearby), it must reject for collision exactly the grasps whose grown boxes fcl's
    # own tree manager finds touching, and give each kept grasp the manager's nearest distance.
    import fcl

    from cellpose6d.cell import GripperGeometry
    from cellpose6d.collide.grasps import _gripper_fcl_batch

    n = 200
    block, T_obj_grasp = _block_with_grasps(5, n, 0.6, 0.06, 0.05, 0.07)
    g = GripperGeometry(max_approach_angle=float(np.pi))
    frame, insts, hyps = _frame([_T(0.0, 0.0), _T(0.075, 0.01)])
    gf = GraspFilter(gripper=g)
    scene, names = gf.build_scene(frame, hyps, ObjectLibrary([block]), CELL, insts)
    feasible, ranked, rejected = gf.filter_grasps(scene, names[0], g, top_k=None)

    mgr = scene.manager(exclude=names[0])
    T_world_tcp = scene.T_world_cam @ hyps[0].T_cam_obj @ T_obj_grasp
    openings = np.minimum(block.grasps.widths + gf.margin, g.max_opening)

    def touches(o):
        data = fcl.CollisionData(fcl.CollisionRequest())
        mgr.collide(o, data, fcl.defaultCollisionCallback)
        return data.result.is_collision

    grown = _gripper_fcl_batch(g, T_world_tcp, openings, inflate=gf.safety_margin_m)
    hit = np.array([any(touches(o) for _, o in row) for row in grown])
    assert 0 < hit.sum() < n and rejected["width"] == rejected["cone"] == 0
    assert rejected["collision"] == hit.sum() and not (feasible & hit).any()

    req = fcl.DistanceRequest(gjk_solver_type=fcl.GJKSolverType.GST_INDEP)

    def nearest(objs, cap=gf.clearance_cap):
        best = [cap]

        def cb(o1, o2, _):
            d = fcl.distance(o1, o2, req, fcl.DistanceResult())
            best[0] = min(best[0], max(d, 0.0))
            return best[0] <= 0.0, best[0]
        for o in objs:
            mgr.distance(o, None, cb)
        return best[0]

    assert len(ranked) == feasible.sum() > 0
    exact = _gripper_fcl_batch(g, T_world_tcp, openings)
    for gr in ranked:
        assert gr.clearance == pytest.approx(nearest([o for _, o in exact[gr.grasp_index]]), abs=1e-9)


def test_lazy_check_returns_exactly_the_first_of_the_full_ranking():
    # max_free: grasps are checked in the ranking's order in growing batches until the best
    # few are certain; those must be the first of the full ranked list, bit for bit, with
    # grasps left unchecked, and a part with too few feasible grasps is checked in full.
    from cellpose6d.cell import GripperGeometry
    from cellpose6d.collide import grasps as G

    n = 160
    block, _ = _block_with_grasps(11, n, 0.5, 0.05, 0.04, 0.06)
    g = GripperGeometry(max_approach_angle=float(np.pi / 3))
    frame, insts, hyps = _frame([_T(0.0, 0.0), _T(0.075, 0.01)])
    gf = GraspFilter(gripper=g)
    scene, names = gf.build_scene(frame, hyps, ObjectLibrary([block]), CELL, insts)
    full_feas, full, full_rej = gf.filter_grasps(scene, names[0], g, top_k=None)
    assert 10 < full_feas.sum() < n - 2 * G.LAZY_FIRST_BATCH

    def sig(grasps):
        return [(x.grasp_index, x.score, x.clearance, x.T_cam_tcp.tobytes(), x.width) for x in grasps]
    unchecked = []
    for k in (1, 3, 5, 12):
        feas, got, rej = gf.filter_grasps(scene, names[0], g, top_k=5, max_free=k)
        assert sig(got) == sig(full[:min(k, 5)])
        assert not (feas & ~full_feas).any()                  # nothing checked comes out otherwise
        assert rej["width"] == full_rej["width"] and rej["cone"] == full_rej["cone"]
        assert all(rej[r] <= full_rej[r] for r in G.REASONS)
        unchecked.append(n - int(feas.sum()) - sum(rej.values()))
    assert unchecked[0] > 0 and unchecked == sorted(unchecked, reverse=True)
    feas, got, rej = gf.filter_grasps(scene, names[0], g, top_k=None, max_free=int(full_feas.sum()) + 1)
    assert sig(got) == sig(full) and feas.tolist() == full_feas.tolist() and rej == full_rej  # checked in full
    assert sig(gf.filter_grasps(scene, names[0], g, top_k=5)[1]) == sig(full[:5])

    # through check(): the same reports but for the unchecked grasps
    off = GraspFilter(gripper=g, max_grasps=3).check(frame, hyps, ObjectLibrary([block]), CELL, insts)
    on = GraspFilter(gripper=g, max_grasps=3, max_free_grasps=3).check(frame, hyps, ObjectLibrary([block]), CELL,
                                                                       insts)
    assert [sig(r.grasps) for r in on] == [sig(r.grasps) for r in off]
    assert [r.plausible for r in on] == [r.plausible for r in off] and on[0].n_unchecked > 0
    assert on[0].n_unchecked + on[0].n_feasible + sum(on[0].rejected.values()) == n == off[0].n_grasps



def test_surface_stride_is_the_rounded_ratio_to_the_full_median():
    # The surface grid's stride is confirmed by counts around a subsample's median: it must be
    # round(c / median) of all valid depths, also where the median sits at a rounding boundary.
    from cellpose6d.collide.scene import surface_stride

    rng = np.random.default_rng(3)
    for i in range(60):
        D = rng.uniform(0.3, 1.5, (48, 64)).astype(np.float32)
        D[rng.random(D.shape) < rng.uniform(0, 0.6)] = 0
        if i % 3 == 0:  # a far background on a part of the frame: the subsample's median is off
            D[:, : rng.integers(10, 40)] = 3.0
        med = float(np.median(D[D > 0]))
        for c in (0.006 * 600, 2.5 * med, 3.5 * med * (1 + 1e-9), 1.5 * med, 0.5, 1e-3):
            assert surface_stride(D, c) == max(1, int(round(c / med))), (i, c)
    assert surface_stride(np.zeros((8, 8), np.float32), 3.6) is None


def test_all_parts_in_one_batch_give_each_parts_own_results():
    # check() tests the grasps of every part in one vectorised batch (filter_parts): each part's
    # feasibility, rejection counts and ranked grasps must be bitwise those of its own batch.
    from cellpose6d.cell import GripperGeometry

    n = 120
    block, _ = _block_with_grasps(2, n, 0.6, 0.05, 0.04, 0.06)
    g = GripperGeometry(max_approach_angle=float(np.pi / 2.5))
    frame, insts, hyps = _frame([_T(0.0, 0.0), _T(0.075, 0.01), _T(-0.07, -0.03), _T(0.15, 0.1)])
    for h in hyps[:2]:  # float32-born poses: not orthonormal to 1e-9 (scipy's other quaternion path)
        h.T_cam_obj = h.T_cam_obj.astype(np.float32).astype(np.float64)
    gf = GraspFilter(gripper=g)
    scene, names = gf.build_scene(frame, hyps, ObjectLibrary([block]), CELL, insts, pool=gf._scene_pool)
    both = gf.filter_parts(scene, names, g, top_k=4)
    one = {nm: gf.filter_grasps(scene, nm, g, top_k=4) for nm in names}

    def sig(res):
        feas, grasps, rej = res
        return (feas.tolist(), rej, [(x.grasp_index, x.score, x.clearance, x.T_cam_tcp.tobytes()) for x in grasps])
    assert [sig(both[nm]) for nm in names] == [sig(one[nm]) for nm in names]
    assert sum(len(both[nm][1]) for nm in names) >= 4 and all(sum(both[nm][2].values()) > 0 for nm in names)


def test_windowed_dilation_is_the_whole_image_dilation():
    import cv2

    from cellpose6d.collide.scene import _dilate

    rng = np.random.default_rng(4)
    for i in range(40):
        m = np.zeros((60, 80), bool)
        v, u = rng.integers(0, 60), rng.integers(0, 80)   # blobs anywhere, image edges included
        dv, du = rng.integers(0, 9, 2)
        m[max(v - dv, 0):v + rng.integers(1, 9), max(u - du, 0):u + rng.integers(1, 9)] = True
        m |= rng.random(m.shape) < (0.002 if i % 2 else 0.0)
        for px in (1, 2, 3):
            full = cv2.dilate(m.astype(np.uint8), np.ones((2 * px + 1, 2 * px + 1), np.uint8)).astype(bool)
            assert np.array_equal(_dilate(m, px), full), (i, px)
    assert not _dilate(np.zeros((5, 5), bool), 2).any()


def test_dilation_within_given_boxes_is_the_whole_image_dilation():
    import cv2

    from cellpose6d.collide.scene import _dilate_within
    from cellpose6d.types import mask_box

    rng = np.random.default_rng(7)
    for i in range(30):
        m = np.zeros((60, 80), bool)
        v, u = rng.integers(0, 60), rng.integers(0, 80)
        m[max(v - 4, 0):v + rng.integers(1, 9), max(u - 3, 0):u + rng.integers(1, 9)] = True
        u0, v0, u1, v1 = mask_box(m)
        # a second box holding no pixel and boxes reaching past the image: the window only grows
        extra = (int(rng.integers(0, 70)), int(rng.integers(0, 50)), 85, 65)
        for px in (0, 1, 2, 3):
            full = (cv2.dilate(m.astype(np.uint8), np.ones((2 * px + 1, 2 * px + 1), np.uint8)).astype(bool)
                    if px else m)
            got = m.copy()
            win = _dilate_within(got, [(u0, v0, u1, v1), extra], px)
            assert np.array_equal(got, full), (i, px)
            assert not full[~np.pad(np.ones(got[win].shape, bool), ((win[0].start, 60 - win[0].stop),
                                                                   (win[1].start, 80 - win[1].stop)))].any()
    assert _dilate_within(np.zeros((5, 5), bool), [], 2) is None


def test_convex_hull_and_its_planes_bound_the_mesh_distance_from_below():
    import fcl

    from cellpose6d.collide.scene import HULL_MAX_VERTICES, mesh_bvh, mesh_hull, mesh_support_planes
    from cellpose6d.objects.library import load_builtin

    rng = np.random.default_rng(3)
    req = fcl.DistanceRequest(gjk_solver_type=fcl.GJKSolverType.GST_INDEP)
    n_hulls, n_far, n_planes_far = 0, 0, 0
    for m in load_builtin():
        hull, bvh, (N, off) = mesh_hull(m.mesh), mesh_bvh(m.mesh), mesh_support_planes(m.mesh)
        assert np.allclose(np.linalg.norm(N, axis=1), 1.0)
        assert np.all(np.asarray(m.mesh.vertices) @ N.T <= off + 1e-12)  # the mesh inside every plane
        if hull is None:  # more vertices than fcl scans exhaustively
            assert len(m.mesh.convex_hull.vertices) > HULL_MAX_VERTICES
        else:
            n_hulls += 1
        part = fcl.CollisionObject(bvh, fcl.Transform())
        conv = None if hull is None else fcl.CollisionObject(hull, fcl.Transform())
        for _ in range(25):
            q = rng.normal(size=4)
            q /= np.linalg.norm(q)
            size, c = rng.uniform(0.005, 0.04, 3), rng.uniform(-1, 1, 3) * m.diameter
            box = fcl.CollisionObject(fcl.Box(*size), fcl.Transform(q, c))
            d = fcl.distance(part, box, req, fcl.DistanceResult())
            if d <= 0:
                continue
            R = fcl.Transform(q, c).getRotation()
            gap = float((N @ c - np.abs(N @ R) @ (size / 2) - off).max())
            assert gap - 1e-6 <= d, (m.name, gap, d)  # fcl's distance: within its GJK tolerance
            n_planes_far += gap > 0
            if conv is not None:                      # GJK: within its tolerance
                dh = fcl.distance(conv, box, req, fcl.DistanceResult())
                assert dh - 1e-6 <= d, (m.name, dh, d)
                n_far += dh > 0
    assert n_hulls >= 2 and n_far > 5 and n_planes_far > 40  # the bounds are not trivially zero


def test_static_geometry_explains_a_noisy_floor_within_its_measured_spread():
    # an empty bin seen with 1 mm and with 8 mm per-pixel noise: the 6 mm tolerance leaves the
    # noisy floor as spikes in the surface mesh; 3 sigma of the floor's own spread removes them
    quiet, _, _ = _frame([], noise=0.001)
    noisy, _, _ = _frame([], noise=0.008)
    sq = CollisionScene(CELL, [], quiet)
    assert sq.static_explain_used_m == pytest.approx(0.006)  # 3 x 1 mm < 6 mm: the fixed tolerance
    fixed = CollisionScene(CELL, [], noisy, static_explain_noise_k=0.0)
    adaptive = CollisionScene(CELL, [], noisy)
    # the median absolute residual within 3 cm is taken: 3 x 1.4826 x (a little under 0.674 x 8 mm)
    assert 0.019 < adaptive.static_explain_used_m < 0.025
    assert fixed.static_explain_used_m == pytest.approx(0.006)
    assert fixed.surface_triangles > 20 and adaptive.surface_triangles < fixed.surface_triangles // 4
    capped = CollisionScene(CELL, [], noisy, static_explain_max_m=0.01)
    assert capped.static_explain_used_m == pytest.approx(0.01)
    with pytest.raises(InputError, match="static_explain"):
        CollisionScene(CELL, [], noisy, static_explain_max_m=0.001)

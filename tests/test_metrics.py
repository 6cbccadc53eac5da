"""Pose metrics: hand-worked cases and cross-metric invariants."""
import numpy as np
import pytest
import trimesh

from cellpose6d.errors import InputError
from cellpose6d.eval import metrics as M
from cellpose6d.geometry.rotations import random_rotations, rotation_about_axis
from cellpose6d.geometry.symmetry import symmetry_transforms
from cellpose6d.geometry.transforms import make_pose
from cellpose6d.objects.model import ObjectModel
from cellpose6d.types import CameraIntrinsics

I3, Z3 = np.eye(3), np.zeros(3)
EXT = np.array([0.08, 0.05, 0.03])
BOX = trimesh.creation.box(EXT)
CORNERS = np.asarray(BOX.vertices)  # a point set invariant under the box's 180-degree flips
K = CameraIntrinsics(500.0, 500.0, 32.0, 24.0, 64, 48)


def box_model():
    flips = [make_pose(rotation_about_axis(a, np.pi), Z3) for a in np.eye(3)]
    return ObjectModel("box", 1, BOX, float(np.linalg.norm(EXT)), symmetries_discrete=np.stack(flips))


def test_pure_translation():
    t = np.array([0.003, -0.004, 0.0])  # |t| = 5 mm
    assert np.isclose(M.add(I3, t, I3, Z3, CORNERS), 0.005)
    assert np.isclose(M.mssd(I3, t, I3, Z3, CORNERS), 0.005)
    assert M.adds(I3, t, I3, Z3, CORNERS) <= 0.005 + 1e-15
    r, tr = M.re_te(I3, t, I3, Z3)
    assert r == 0.0 and np.isclose(tr, 0.005)


def test_flip_of_symmetric_model():
    Rz = rotation_about_axis([0, 0, 1], np.pi)
    t = np.array([0.0, 0.0, 0.6])
    # every corner (x, y, z) -> (-x, -y, z): distance 2 sqrt(x^2 + y^2)
    expected_add = 2 * np.hypot(0.04, 0.025)
    assert np.isclose(M.add(Rz, t, I3, t, CORNERS), expected_add)
    assert M.adds(Rz, t, I3, t, CORNERS) < 1e-12
    assert M.add_or_adds(Rz, t, I3, t, CORNERS, symmetric=True) < 1e-12
    assert np.isclose(M.add_or_adds(Rz, t, I3, t, CORNERS, symmetric=False), expected_add)
    syms = symmetry_transforms(box_model())
    assert M.mssd(Rz, t, I3, t, CORNERS, syms) < 1e-12
    assert M.mspd(Rz, t, I3, t, CORNERS, K, syms) < 1e-9
    assert M.mssd(Rz, t, I3, t, CORNERS) > 0.09  # without symmetries it is a large error
    assert M.proj_2d(Rz, t, I3, t, CORNERS, K, syms) < 1e-9
    assert np.isclose(M.re(Rz, I3), 180.0)


def test_adds_le_add_and_mssd_ge_add_random():
    pts = trimesh.sample.sample_surface(BOX, 300, seed=0)[0]
    Rs = random_rotations(40, seed=1)
    rng = np.random.default_rng(2)
    for i in range(0, 40, 2):
        te_, tg_ = rng.normal(0, 0.02, 3) + [0, 0, 0.5], rng.normal(0, 0.02, 3) + [0, 0, 0.5]
        a = M.add(Rs[i], te_, Rs[i + 1], tg_, pts)
        s = M.adds(Rs[i], te_, Rs[i + 1], tg_, pts)
        assert s <= a + 1e-12
        assert M.mssd(Rs[i], te_, Rs[i + 1], tg_, pts) >= a - 1e-12


def test_mssd_rotation_hand_worked():
    pts = np.array([[0.05, 0, 0], [0, 0.02, 0]])
    th = np.deg2rad(30)
    e = M.mssd(rotation_about_axis([0, 0, 1], th), Z3, I3, Z3, pts)
    assert np.isclose(e, 2 * 0.05 * np.sin(th / 2))  # chord of the farthest point


def test_projection_errors_hand_worked():
    pts = np.array([[0.01, 0.0, 0.0], [-0.01, 0.02, 0.0], [0.0, -0.01, 0.0]])  # all at z = t_z
    t_g = np.array([0.0, 0.0, 0.5])
    t_e = t_g + [0.002, 0.0, 0.0]
    px = 500.0 * 0.002 / 0.5  # 2 px
    assert np.isclose(M.proj_2d(I3, t_e, I3, t_g, pts, K), px)
    assert np.isclose(M.mspd(I3, t_e, I3, t_g, pts, K), px)
    assert np.isclose(M.proj_2d(I3, t_e, I3, t_g, pts, K.K), px)  # 3x3 matrix works too


def test_recall_at_strict_threshold():
    errs = [0.005, 0.0099, 0.0101, np.inf, np.nan]
    assert M.recall_at(errs, 0.1, frac=0.1) == pytest.approx(2 / 5)
    assert M.recall_at([0.5], 1.0, frac=0.5) == 0.0  # strict <, as bop_toolkit
    assert M.recall_at([0.01, 0.03], [0.2, 0.2], frac=0.1) == 0.5
    assert np.isnan(M.recall_at([], 0.1))


def test_auc_conventions():
    for conv in ("vocap", "exact"):
        assert M.auc(np.zeros(10), convention=conv) == 1.0
        assert M.auc(np.full(10, 0.1), convention=conv) == 0.0
        assert M.auc([0.2, np.inf, np.nan], convention=conv) == 0.0
    # hand-worked: errors 2 and 4 cm
    assert M.auc([0.02, 0.04]) == pytest.approx(0.9)            # VOCap step sampling
    assert M.auc([0.02, 0.04], convention="exact") == pytest.approx(0.7)  # (0.8 + 0.6) / 2
    e = np.random.default_rng(0).uniform(0, 0.12, 2000)
    assert 0 <= M.auc(e) - M.auc(e, convention="exact") <= 1 / len(e) + 1e-12
    with pytest.raises(InputError):
        M.auc([0.0], convention="trapz")


def test_accuracy_curve():
    th, acc = M.accuracy_curve([0.0, 0.05, 0.2], 0.1, n=11)
    assert acc[0] == pytest.approx(1 / 3) and acc[5] == pytest.approx(2 / 3) and acc[-1] == pytest.approx(2 / 3)
    assert np.all(np.diff(acc) >= 0)


def test_deg_cm():
    assert M.within_deg_cm(4.9, 0.049) is True
    assert M.within_deg_cm(5.1, 0.01) is False
    assert M.within_deg_cm(1.9, 0.021, deg=2, cm=2) is False
    np.testing.assert_array_equal(M.within_deg_cm([1, 6], [0.01, 0.01]), [True, False])


def test_bop_average_recalls_hand_worked():
    # MSSD thresholds 0.05..0.5 d: e = 0 -> 10/10, e = 0.1 d -> 8/10 (strict), missed -> 0
    assert M.ar_mssd([0.0, 0.1, np.inf], 1.0) == pytest.approx((1 + 0.8 + 0) / 3)
    # MSPD at 1280 px width: thresholds 10..100 px
    assert M.ar_mspd([9.0, 10.0, 55.0], image_width=1280) == pytest.approx((10 + 9 + 5) / 30)
    v = np.stack([np.zeros(10), np.ones(10)])
    assert M.ar_vsd(v) == pytest.approx(0.5)
    assert M.ar_bop(0.5, 0.6, 0.7) == pytest.approx(0.6)
    assert len(M.VSD_TAUS) == 10 and M.VSD_TAUS[0] == 0.05 and M.VSD_TAUS[-1] == 0.5
    assert M.VSD_DELTA_M == 0.015


def test_vsd_hand_worked():
    dg = np.array([[1.0, 1.0, 0.0, 0.0]])
    de = np.array([[1.0, 0.0, 1.0, 0.0]])
    dt = np.array([[1.0, 1.0, 1.0, 0.0]])
    # visible: gt {0, 1}, est {0, 2}; union 3, intersection 1 (distance 0)
    np.testing.assert_allclose(M.vsd(de, dg, dt, 1.0, taus=[0.1]), [2 / 3])
    # estimate 5 cm behind, hidden by the test depth but visible in GT -> counted visible
    e = M.vsd(np.array([[1.05]]), np.array([[1.0]]), np.array([[1.0]]), 0.1, taus=[0.3, 0.6])
    np.testing.assert_allclose(e, [1.0, 0.0])
    assert np.all(M.vsd(np.zeros((2, 2)), np.zeros((2, 2)), np.ones((2, 2)), 0.1) == 1.0)  # empty union


def test_vsd_identical_renders_and_from_poses():
    from cellpose6d.render.raycast import render_depth

    T = make_pose(rotation_about_axis([1, 1, 0], 0.5), [0.0, 0.0, 0.5])
    d_gt, _ = render_depth([BOX], [T], K)
    assert (d_gt > 0).sum() > 100
    diam = float(np.linalg.norm(EXT))
    assert np.all(M.vsd(d_gt, d_gt, d_gt, diam) == 0.0)
    assert np.all(M.vsd(d_gt, d_gt, d_gt, diam, K=K) == 0.0)
    R, t = T[:3, :3], T[:3, 3]
    assert np.all(M.vsd_from_poses(R, t, R, t, BOX, d_gt, K, diam) == 0.0)
    # 1 cm deeper: |d_e - d_g| ~ 0.01 m = 0.105 d: wrong for tau <= 0.1, right above (z and ray
    # distance differ slightly off-axis, so taus near 0.105 d are avoided)
    e = M.vsd_from_poses(R, t + [0, 0, 0.01], R, t, BOX, d_gt, K, diam, taus=[0.05, 0.2, 0.3])
    assert e[0] > 0.9 and e[2] < 0.1 and e[1] <= e[0]
    # far off to the side: no overlap -> error 1
    e = M.vsd_from_poses(R, t + [0.3, 0, 0], R, t, BOX, d_gt, K, diam)
    np.testing.assert_allclose(e, 1.0)


def test_pose_errors_dict():
    T_g = make_pose(I3, [0, 0, 0.5])
    T_e = make_pose(rotation_about_axis([0, 0, 1], np.pi), [0, 0, 0.5])
    syms = symmetry_transforms(box_model())
    out = M.pose_errors(T_e, T_g, CORNERS, 0.1, K=K, symmetric=True, syms=syms)
    assert out["add_s"] < 1e-12 and out["add"] > 0.09 and out["mssd"] < 1e-12 and out["mspd"] < 1e-9
    assert np.isclose(out["re_deg"], 180.0) and out["te_m"] == 0.0
    out = M.pose_errors(T_e, T_g, CORNERS, 0.1, K=K, depth_test=np.zeros((48, 64)), mesh=BOX)
    assert out["vsd"].shape == (10,)


def test_bad_inputs():
    with pytest.raises(InputError):
        M.add(np.eye(4), Z3, I3, Z3, CORNERS)
    with pytest.raises(InputError):
        M.add(I3, Z3, I3, Z3, np.zeros((0, 3)))
    with pytest.raises(InputError):
        M.mssd(I3, Z3, I3, Z3, CORNERS, syms=np.eye(3))
    with pytest.raises(InputError):
        M.vsd(np.zeros((2, 2)), np.zeros((2, 3)), np.zeros((2, 2)), 0.1)
    with pytest.raises(InputError):
        M.vsd(np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((2, 2)), 0.0)


def _brute(R_e, t_e, R_g, t_g, pts, Kmat, syms):
    """Exhaustive reference: every symmetry, every point, a fresh KD-tree of the posed estimate."""
    from scipy.spatial import cKDTree

    pe = pts @ R_e.T + t_e
    uv_e = pe[:, :2] / pe[:, 2:] * [Kmat[0, 0], Kmat[1, 1]] + Kmat[:2, 2]
    mssd = mspd = proj = np.inf
    for s in syms:
        pg = pts @ (R_g @ s[:3, :3]).T + (R_g @ s[:3, 3] + t_g)
        uv_g = pg[:, :2] / pg[:, 2:] * [Kmat[0, 0], Kmat[1, 1]] + Kmat[:2, 2]
        mssd = min(mssd, np.linalg.norm(pe - pg, axis=1).max())
        mspd = min(mspd, np.linalg.norm(uv_e - uv_g, axis=1).max())
        proj = min(proj, np.linalg.norm(uv_e - uv_g, axis=1).mean())
    adds = cKDTree(pe).query(pts @ R_g.T + t_g)[0].mean()
    return mssd, mspd, proj, adds


def test_prepared_model_equals_exhaustive_search():
    """The profiler's cached / branch-and-bound evaluation gives the exhaustive values, for
    estimates near and far from GT and exactly at a symmetric GT pose (72 symmetries)."""
    from scipy.spatial.transform import Rotation

    from cellpose6d.objects.model import ContinuousSymmetry

    ring = trimesh.creation.annulus(0.02, 0.035, 0.015)
    flip = make_pose(rotation_about_axis([1, 0, 0], np.pi), Z3)
    model = ObjectModel("ring", 1, ring, 0.075, symmetries_discrete=flip[None],
                        symmetries_continuous=[ContinuousSymmetry(np.array([0.0, 0, 1]))])
    syms = symmetry_transforms(model)
    assert len(syms) == 72
    pts = trimesh.sample.sample_surface(ring, 500, seed=3)[0]
    pm = M.PreparedModel(pts, syms)
    Kc = CameraIntrinsics(600.0, 600.0, 320.0, 240.0, 640, 480)
    rng = np.random.default_rng(4)
    R_g, t_g = Rotation.random(random_state=5).as_matrix(), np.array([0.02, -0.01, 0.6])
    gt = pm.gt(R_g, t_g, Kc)
    cases = [(R_g @ Rotation.from_rotvec(rng.normal(size=3) * sc).as_matrix(), t_g + rng.normal(0, 0.01 * sc, 3))
             for sc in (0.02, 0.2, 2.0, 0.02, 0.2, 2.0)]
    cases.append((R_g @ syms[40][:3, :3], t_g + R_g @ syms[40][:3, 3]))  # exactly a symmetric pose
    for R_e, t_e in cases:
        mssd, mspd, proj, adds = _brute(R_e, t_e, R_g, t_g, pts, Kc.K, syms)
        assert gt.mssd(R_e, t_e) == pytest.approx(mssd, abs=1e-12)
        assert gt.mspd(R_e, t_e) == pytest.approx(mspd, abs=1e-8)
        assert gt.proj_2d(R_e, t_e) == pytest.approx(proj, abs=1e-8)
        assert pm.adds(R_e, t_e, R_g, t_g) == pytest.approx(adds, abs=1e-12)
        assert M.adds(R_e, t_e, R_g, t_g, pts) == pytest.approx(adds, abs=1e-12)
        assert M.mssd(R_e, t_e, R_g, t_g, pts, syms) == pytest.approx(mssd, abs=1e-12)
    assert gt.mssd(*cases[-1]) < 1e-12 and gt.mspd(*cases[-1]) < 1e-8


# ------------------------------------------------------------------ BOP definitions in the profiler
def _ctx(dataset: str = "data/ycbv/test"):
    """The profiler's metric context on a stand-in config (only the fields it reads)."""
    from types import SimpleNamespace

    from cellpose6d.eval.scoring import MetricContext
    from cellpose6d.objects.model import ObjectLibrary

    cfg = SimpleNamespace(dataset=dataset, objects="unused", bop_metrics=False, vsd_stride=1, num_threads=1)
    return MetricContext(cfg, ObjectLibrary([]))


def _errors(ctx, model, T_e, T_g):
    from cellpose6d.eval.scoring import MetricTask, instance_errors

    return instance_errors(ctx, model, T_e, T_g, MetricTask(None, K, {}), None, bop=False)


def test_profiler_mssd_mspd_use_bop_symmetry_steps():
    """A disc with a continuous symmetry about z, turned 5 degrees about z. BOP samples the
    symmetry every 360/315 degrees, so the closest symmetric pose is 4 steps = 32/7 degrees
    away and the residual turn is 3/7 degrees (36 steps would leave all 5 degrees): every rim
    vertex (r = 50 mm) moves by the chord 2 r sin(3/14 deg) = 0.37400 mm, and the nearest rim
    (z = 0.59 m, optical axis = symmetry axis) by f / z times that in the image."""
    from cellpose6d.objects.model import ContinuousSymmetry

    disc = trimesh.creation.cylinder(radius=0.05, height=0.02, sections=72)
    model = ObjectModel("disc", 1, disc, float(2 * np.hypot(0.05, 0.01)),
                        symmetries_continuous=[ContinuousSymmetry(np.array([0.0, 0.0, 1.0]))],
                        points=trimesh.sample.sample_surface(disc, 300, seed=1)[0], adds_symmetric=True)
    T_g = make_pose(I3, [0.0, 0.0, 0.6])
    T_e = make_pose(rotation_about_axis([0, 0, 1], np.deg2rad(5.0)), [0.0, 0.0, 0.6])
    e = _errors(_ctx(), model, T_e, T_g)
    chord = 2 * 0.05 * np.sin(np.deg2rad(3 / 7) / 2)
    assert chord == pytest.approx(3.7400e-4, abs=1e-8)
    assert e["mssd_m"] == pytest.approx(chord, abs=1e-12)
    assert e["mspd_px"] == pytest.approx(500.0 * chord / 0.59, abs=1e-9)  # 0.31695 px
    assert M.BOP_N_CONTINUOUS == 315  # ceil(pi / 0.01), bop_toolkit max_sym_disc_step = 0.01


def test_profiler_mssd_is_over_mesh_vertices():
    """A box turned 10 degrees about z (its flips are farther): the largest displacement is a
    corner's, at r = sqrt(40^2 + 25^2) mm from the axis: 2 r sin(5 deg) = 8.2223 mm. Surface
    samples miss the corners and under-report it."""
    model = ObjectModel("box", 1, BOX, float(np.linalg.norm(EXT)),
                        symmetries_discrete=box_model().symmetries_discrete,
                        points=trimesh.sample.sample_surface(BOX, 200, seed=2)[0])
    T_g = make_pose(I3, [0.0, 0.0, 0.6])
    T_e = make_pose(rotation_about_axis([0, 0, 1], np.deg2rad(10.0)), [0.0, 0.0, 0.6])
    want = 2 * np.hypot(0.04, 0.025) * np.sin(np.deg2rad(5.0))
    assert want == pytest.approx(8.2223e-3, abs=1e-7)
    assert _errors(_ctx(), model, T_e, T_g)["mssd_m"] == pytest.approx(want, abs=1e-12)
    assert M.mssd(I3 @ T_e[:3, :3], T_e[:3, 3], I3, T_g[:3, 3], model.points) < want - 1e-5


def test_vsd_delta_per_dataset():
    """bop_toolkit eval_bop19_pose: delta 15 mm, 5 mm for ITODD. A pixel whose model surface is
    10 mm behind the test depth is visible with 15 mm (both renders agree: error 0) and hidden
    with 5 mm (empty union: error 1)."""
    from cellpose6d.eval.scoring import dataset_name_split

    assert M.vsd_delta_m("itodd") == 0.005 and M.vsd_delta_m("ycbv") == M.vsd_delta_m("lmo") == 0.015
    assert dataset_name_split("somewhere/itodd/test") == ("itodd", "test")
    assert _ctx("somewhere/itodd/test").vsd_delta_m == 0.005 and _ctx().vsd_delta_m == 0.015
    d, dt = np.array([[1.0]]), np.array([[0.99]])
    assert M.vsd(d, d, dt, 0.1, taus=[0.1], delta=0.015)[0] == 0.0
    assert M.vsd(d, d, dt, 0.1, taus=[0.1], delta=0.005)[0] == 1.0


def test_bop_recalls_match_estimates_to_targets_as_bop_toolkit():
    """One image: two targets of object 1 (gt 0, gt 1; d = 0.1 m), object 2 seen 5 % (no
    target) and 90 % (a target nobody found), three estimates of object 1 with scores 0.9, 0.5,
    0.3. bop_toolkit keeps the two best estimates (two targets), then per threshold matches in
    score order to the lowest-error free target below it: e0 -> gt 1 (MSSD 0.04 d) at every
    threshold, e1 -> gt 0 (0.12 d) from 0.15 d on, e2 (perfect on gt 0) is never used. MSSD:
    2 thresholds x 1/3 + 8 x 2/3 -> 0.6; MSPD (e0-gt1 3 px, e1-gt0 22 px): 4 x 1/3 + 6 x 2/3 ->
    0.533; VSD (e0-gt1 0.1, e1-gt0 0.2, e1-gt1 0.0 at every tau): 4 x 1/3 + 6 x 2/3 -> 0.533.
    Assigning by mask instead (e0 -> gt 0, e1 -> gt 1) would give AR_MSSD 14 / 30."""
    from cellpose6d.eval.report import bop_recalls

    def inst(gi, oid, visib):
        return {"gt_index": gi, "obj_id": oid, "visib_fract": visib, "diameter_m": 0.1, "sample": 0,
                "detected": False}

    def pair(k, gi, mssd, mspd, vsd):
        return {"est": k, "gt_index": gi, "errors": {"mssd_m": mssd, "mspd_px": mspd, "vsd": [vsd] * 10}}

    rec = {"instances": [inst(0, 1, 0.5), inst(1, 1, 0.5), inst(2, 2, 0.05), inst(3, 2, 0.9)],
           "bop": {"estimates": [{"obj_id": 1, "score": s} for s in (0.9, 0.5, 0.3)],
                   "pairs": [pair(0, 0, 0.030, 30.0, 0.9), pair(0, 1, 0.004, 3.0, 0.1),
                             pair(1, 0, 0.012, 22.0, 0.2), pair(1, 1, 0.002, 1.0, 0.0),
                             pair(2, 0, 0.000, 0.0, 0.0)]}}
    b = bop_recalls([rec], image_width=640)
    assert b["n_targets"] == 3
    assert b["ar_mssd"] == pytest.approx(0.6)
    assert b["ar_mspd"] == pytest.approx(16 / 30) and b["ar_vsd"] == pytest.approx(16 / 30)
    assert b["ar"] == pytest.approx((0.6 + 16 / 30 + 16 / 30) / 3)
    assert bop_recalls([rec], obj_id=2)["ar_mssd"] == 0.0  # its one target was missed
    failed = {"instances": [inst(0, 1, 0.5)], "error": "estimate: StageError: ..."}  # no estimates: misses
    assert bop_recalls([rec, failed])["n_targets"] == 4
    assert bop_recalls([failed]) is None

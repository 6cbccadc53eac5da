"""Several FPFH hypotheses per part: principal-axis flips (hand-worked geometry) and a
flipped pose recovered by its flip hypothesis, refinement and depth verification."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from cellpose6d import registry
from cellpose6d.errors import ConfigError
from cellpose6d.estimate.hypotheses import (distinct, flip_about, flip_mismatch, is_declared_symmetry,
                                            plausible_flips, pose_distance, principal_axes, turn_about)
from cellpose6d.eval.metrics import add
from cellpose6d.geometry.transforms import backproject, make_pose
from cellpose6d.objects.library import load_builtin
from cellpose6d.objects.meshes import build_model
from cellpose6d.render.raycast import render_depth
from cellpose6d.types import CameraIntrinsics, Frame, Hypothesis, Instance
from cellpose6d.verify.depth import DepthVerifier

K = CameraIntrinsics(600.0, 600.0, 319.5, 239.5, 640, 480)


@pytest.fixture(scope="module")
def lib():
    return load_builtin(with_grasps=False)


def test_flip_about_hand_worked():
    # half-turn about z through (1, 0, 0): x -> 2 - x, y -> -y, z kept
    F = flip_about([0, 0, 2.0], np.array([1.0, 0, 0]))
    np.testing.assert_allclose(F[:3, :3], np.diag([-1.0, -1.0, 1.0]), atol=1e-12)
    np.testing.assert_allclose(F @ [3.0, 1.0, 5.0, 1.0], [-1.0, -1.0, 5.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(F @ F, np.eye(4), atol=1e-12)  # an involution
    # about the diagonal x = y through the origin: swaps x and y, negates z
    D = flip_about([1.0, 1.0, 0.0], np.zeros(3))
    np.testing.assert_allclose(D @ [1.0, 0, 0, 1], [0, 1.0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(D @ [0, 0, 1.0, 1], [0, 0, -1.0, 1], atol=1e-12)


def test_turn_about_hand_worked():
    # quarter turn about z through (1, 0, 0): (2, 0, 0) -> (1, 1, 0), the centre stays
    T = turn_about([0, 0, 1.0], np.array([1.0, 0, 0]), np.pi / 2)
    np.testing.assert_allclose(T @ [2.0, 0, 0, 1], [1.0, 1.0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(T @ [1.0, 0, 3.0, 1], [1.0, 0, 3.0, 1], atol=1e-12)
    # a half-turn is the flip
    np.testing.assert_allclose(turn_about([1.0, 2, 3], np.ones(3), np.pi), flip_about([1.0, 2, 3], np.ones(3)),
                               atol=1e-12)
    # a rod of revolution (no declared symmetry) looks alike turned by any quarter about its axis
    rod = build_model("rod", 1, trimesh.creation.cylinder(radius=0.01, height=0.1, sections=64), n_points=1000, seed=0)
    names = [n for n, _ in plausible_flips(rod, steps=4)]
    assert {"turn-major-90", "flip-major", "turn-major-270"} <= set(names)
    halves = [n for n, _ in plausible_flips(rod, steps=2)]
    assert halves == [n for n in names if n.startswith("flip-")]


def test_principal_axes_of_a_box_point_set():
    # the 8 corners of a 4 x 2 x 1 box centred at (5, 0, 0), rotated 90 degrees about z:
    # longest extent along y, then x, then z
    c = np.array([[x, y, z] for x in (-2, 2) for y in (-1, 1) for z in (-0.5, 0.5)], float)
    pts = c[:, [1, 0, 2]] + [5.0, 0, 0]
    centre, axes, var = principal_axes(pts)
    np.testing.assert_allclose(centre, [5.0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(np.abs(axes), np.array([[0, 1, 0], [1, 0, 0], [0, 0, 1.0]]), atol=1e-9)
    assert (axes.max(axis=0) > 0).all()  # signed: largest component positive
    # variances of the 8 corners (n - 1 normalisation): 4 * 8 / 7, 1 * 8 / 7, 0.25 * 8 / 7
    np.testing.assert_allclose(var, np.array([4.0, 1.0, 0.25]) * 8 / 7, rtol=1e-9)
    # a half-turn about any principal axis maps the corners onto themselves
    for k in range(3):
        assert flip_mismatch(pts, flip_about(axes[:, k], centre)) < 1e-9


def test_flip_mismatch_and_pose_distance_hand_worked():
    pts = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 2.0, 0]])
    # about x through the origin: (0, 2, 0) -> (0, -2, 0), nearest original point at sqrt(5); others map onto themselves
    assert flip_mismatch(pts, flip_about([1.0, 0, 0], np.zeros(3))) == pytest.approx(np.sqrt(5) / 3)
    m = build_model("rod", 1, trimesh.creation.box([0.2, 0.02, 0.02]), n_points=500, seed=0)
    F = flip_about([0, 0, 1.0], np.zeros(3))
    # the rod's samples move by 2 |(x, y)|: mean ADD between a pose and its flip, independently from the samples
    p = m.points
    assert pose_distance(m, np.eye(4), F) == pytest.approx(np.mean(2 * np.linalg.norm(p[:, :2], axis=1)))
    assert pose_distance(m, make_pose(np.eye(3), [0, 0, 0.01]), np.eye(4)) == pytest.approx(0.01)


def test_plausible_flips_box_versus_declared_symmetry():
    box = build_model("box", 1, trimesh.creation.box([0.12, 0.06, 0.03]), n_points=1000, seed=0)
    names = [n for n, _ in plausible_flips(box)]
    assert names == ["flip-major", "flip-middle", "flip-minor"]  # a plain box: every half-turn looks alike
    sym = build_model("box", 1, trimesh.creation.box([0.12, 0.06, 0.03]), n_points=1000, seed=0,
                      symmetries_discrete=np.array([flip_about([1.0, 0, 0], np.zeros(3))]))
    assert is_declared_symmetry(sym, flip_about([1.0, 0, 0], np.zeros(3)))
    assert [n for n, _ in plausible_flips(sym)] == ["flip-middle", "flip-minor"]
    # an L-shaped part: the half-turn that moves the short leg far from itself is not offered
    leg = trimesh.creation.box([0.02, 0.1, 0.02])
    leg.apply_translation([0.04, 0.04, 0])
    ell = build_model("ell", 1, trimesh.util.concatenate([trimesh.creation.box([0.1, 0.02, 0.02]), leg]),
                      n_points=1000, seed=0)
    for _, F in plausible_flips(ell):
        assert flip_mismatch(ell.points, F) < 0.1 * ell.diameter
    assert len(plausible_flips(ell)) < 3


def test_distinct_suppresses_near_duplicates():
    m = build_model("box", 1, trimesh.creation.box([0.1, 0.05, 0.02]), n_points=300, seed=0)
    a = make_pose(np.eye(3), [0, 0, 0.5])
    near = make_pose(np.eye(3), [0.001, 0, 0.5])  # 1 mm: the same hypothesis
    far = make_pose(np.eye(3), [0.05, 0, 0.5])
    kept = distinct(m, [(a, 0.9, "a"), (near, 0.8, "near"), (far, 0.7, "far")], 0.1, 5)
    assert [k[2] for k in kept] == ["a", "far"]
    assert [k[2] for k in distinct(m, [(a, 0.9, "a"), (far, 0.7, "far")], 0.1, 1)] == ["a"]


def test_flipped_pose_recovered_by_flip_hypothesis_and_verification(lib):
    """A housing whose pose is reported turned over (the classic pocket-up / pocket-down
    confusion): among the alternatives of that wrong pose is its flip back, and after ICP the
    depth verifier ranks it first."""
    m = lib["housing"]
    T = make_pose(Rotation.from_euler("xyz", [25, -20, 10], degrees=True).as_matrix(), [0.0, 0.0, 0.55])
    depth, ids = render_depth([m.mesh], [T], K)
    frame, mask = Frame(depth=depth.astype(np.float32), intrinsics=K), ids == 0
    est = registry.create("estimator", "fpfh")
    flips = dict(plausible_flips(m))
    assert flips, "the housing's half-turns about its long axes look alike"
    def err(Te):  # ADD up to the housing's declared symmetries (pocket-down is not one of them)
        return min(add(Te[:3, :3], Te[:3, 3], Tg[:3, :3], Tg[:3, 3], m.points)
                   for Tg in [T] + [T @ S for S in m.symmetries_discrete])

    wrong_name, F = next((n, F) for n, F in flips.items() if err(T @ F) > 0.1 * m.diameter)
    T_wrong = T @ F
    pts = backproject(frame.depth, K, mask)
    scene = est.scene_features(pts, est.voxel_frac * m.diameter)
    alts = est.alternatives([(T_wrong, 0.9, 100)], m, scene)
    assert alts[0][3] == "ransac-0" and any(lbl == wrong_name for *_, lbl in alts)
    inst = Instance(mask=mask, obj_ids=["housing"])
    hyps = [Hypothesis("housing", Ta, fit, inst.instance_id, extras={"label": lbl}) for Ta, fit, _, lbl in alts]
    refined = registry.create("refiner", "icp-p2l").refine(frame, [inst], hyps, lib)
    ver = DepthVerifier()
    scores = ver.verify(frame, [inst], refined, lib)
    best, vs = ver.choose_best(frame, [inst], refined, lib, scores)[0]
    assert err(best.T_cam_obj) < 0.1 * m.diameter
    assert best.extras["label"].startswith("flip-")  # a flip of the wrong pose: the true one up to symmetry
    # the wrong (unflipped) pose sees through the model or leaves the mask unexplained
    assert scores[0].score < vs.score - 0.05


def test_estimator_returns_distinct_hypotheses_best_first(lib):
    m = lib["pipe_tee"]
    T = make_pose(Rotation.random(random_state=0).as_matrix(), [0.01, -0.02, 0.5])
    depth, ids = render_depth([m.mesh], [T], K)
    frame = Frame(depth=depth.astype(np.float32), intrinsics=K)
    inst = [Instance(mask=ids == 0, obj_ids=["pipe_tee"])]
    one = registry.create("estimator", "fpfh", restarts=2, hypotheses=1).estimate(frame, inst, lib)
    many = registry.create("estimator", "fpfh", restarts=2, hypotheses=4).estimate(frame, inst, lib)
    assert len(one) == 1 and 1 < len(many) <= 4
    np.testing.assert_array_equal(many[0].T_cam_obj, one[0].T_cam_obj)  # the best is the single-hypothesis result
    for i in range(len(many)):
        for j in range(i):
            assert pose_distance(m, many[i].T_cam_obj, many[j].T_cam_obj) >= 0.1 * m.diameter
    assert all(h.extras["fpfh_hypothesis"] for h in many)


def test_hypotheses_bad_params():
    with pytest.raises(ConfigError):
        registry.create("estimator", "fpfh", hypotheses=0)
    with pytest.raises(ConfigError):
        registry.create("estimator", "fpfh", flip_max_mismatch=0.0)
    with pytest.raises(ConfigError):
        registry.create("estimator", "fpfh", turn_steps=1)

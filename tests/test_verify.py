"""Depth-consistency verifier on rendered bin scenes (real Open3D ray casting, no mocks)."""
import numpy as np
import pytest
import trimesh

from cellpose6d.cell import default_cell
from cellpose6d.collide.scene import static_meshes
from cellpose6d.errors import InputError
from cellpose6d.geometry.transforms import invert, make_pose
from cellpose6d.objects.library import build_model
from cellpose6d.objects.model import ObjectLibrary
from cellpose6d.render.raycast import Renderer
from cellpose6d.types import Frame, Hypothesis, Instance
from cellpose6d.render.model_crop import render_model_crop
from cellpose6d.verify.depth import DepthVerifier

CELL = default_cell()
K = CELL.intrinsics
T_BC = CELL.T_base_cam
EXT = (0.06, 0.04, 0.03)


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _T_cam(x, y, z, R=np.eye(3)):
    return invert(T_BC) @ make_pose(R, [0.6 + x, y, z])


@pytest.fixture(scope="module")
def scene():
    block = build_model("block", 1, trimesh.creation.box(EXT), n_points=500)
    small = build_model("small", 2, trimesh.creation.box((0.03, 0.02, 0.03)), n_points=300)
    cyl = build_model("cyl", 3, trimesh.creation.cylinder(radius=0.02, height=0.05, sections=48), n_points=500)
    lib = ObjectLibrary([block, small, cyl])
    poses = [_T_cam(0.0, 0.0, 0.01 + EXT[2] / 2, _rz(0.2)), _T_cam(0.1, 0.05, 0.01 + 0.025)]
    out = Renderer([block.mesh, cyl.mesh]).render(poses, K, extra_static=static_meshes(CELL, T_BC))
    rng = np.random.default_rng(0)
    depth = out.depth + rng.normal(0, 0.0015, out.depth.shape).astype(np.float32)  # 1.5 mm sensor noise
    depth[out.depth == 0] = 0
    frame = Frame(depth=depth.astype(np.float32), intrinsics=K, T_base_cam=T_BC)
    insts = [Instance(out.ids == 0, ["block"], instance_id=0), Instance(out.ids == 1, ["cyl"], instance_id=1)]
    return frame, insts, lib, poses


def _score(v, scene, T, obj="block", inst=0):
    frame, insts, lib, _ = scene
    return v.verify(frame, insts, [Hypothesis(obj, T, 1.0, inst)], lib)[0]


def test_correct_pose_beats_shifted_and_rotated(scene):
    v = DepthVerifier()
    T = scene[3][0]
    good = _score(v, scene, T)
    assert good.score > 0.85 and good.inlier_fraction > 0.9 and good.coverage > 0.9
    shifted = _score(v, scene, T @ make_pose(np.eye(3), [0.02, 0.0, 0.0]))
    rotated = _score(v, scene, T @ make_pose(_rz(np.deg2rad(30)), [0, 0, 0]))
    assert shifted.score < good.score - 0.2
    assert rotated.score < good.score - 0.1
    assert 0.0 <= shifted.score <= 1.0 and 0.0 <= rotated.score <= 1.0


def test_free_space_violation_only_when_camera_sees_behind_the_model(scene):
    """Floating 2 cm towards the camera: the camera saw the true (farther) surface *through*
    the model: impossible -> violations. Sunk 2 cm away from the camera: the model would just
    be hidden: no violation, but the observed surface is left unexplained (low coverage)."""
    v = DepthVerifier()
    T = scene[3][0]
    z_cam = T[:3, :3].T @ np.array([0, 0, 1.0])  # camera viewing direction in the object frame
    toward = _score(v, scene, T @ make_pose(np.eye(3), -0.02 * z_cam))
    away = _score(v, scene, T @ make_pose(np.eye(3), 0.02 * z_cam))
    assert toward.free_space_violation > 0.8 and toward.score < 0.1
    assert away.free_space_violation < 0.05
    assert away.coverage < 0.1 and away.score < 0.2


def test_symmetric_poses_score_alike(scene):
    v = DepthVerifier()
    T = scene[3][1]
    a = _score(v, scene, T, "cyl", 1)
    b = _score(v, scene, T @ make_pose(trimesh.transformations.rotation_matrix(0.7, [0, 0, 1])[:3, :3], [0, 0, 0]),
               "cyl", 1)
    assert a.score > 0.8
    assert abs(a.score - b.score) < 0.03


def test_out_of_view_and_missing_depth_give_low_score_with_note(scene):
    frame, insts, lib, poses = scene
    v = DepthVerifier()
    h = Hypothesis("block", make_pose(np.eye(3), [5.0, 0, 0.8]), 1.0, 0)
    s = v.verify(frame, insts, [h], lib)[0]
    assert s.score == 0.0 and h.notes
    blank = Frame(depth=np.zeros(frame.depth.shape, np.float32), intrinsics=K)
    h2 = Hypothesis("block", poses[0], 1.0, 0)
    assert v.verify(blank, insts, [h2], lib)[0].score == 0.0 and h2.notes


def test_choose_best_picks_object_and_pose_per_instance(scene):
    frame, insts, lib, poses = scene
    v = DepthVerifier()
    hyps = [Hypothesis("small", poses[0], 0.9, 0), Hypothesis("block", poses[0], 0.5, 0),
            Hypothesis("block", poses[0] @ make_pose(np.eye(3), [0.02, 0, 0]), 0.99, 0),
            Hypothesis("cyl", poses[1], 0.4, 1)]
    best = v.choose_best(frame, insts, hyps, lib)
    assert [h.instance_id for h, _ in best] == [0, 1]
    assert best[0][0] is hyps[1] and best[1][0] is hyps[3]


def test_crop_render_matches_full_renderer(scene):
    lib, poses = scene[2], scene[3]
    full = Renderer([lib["block"].mesh]).render([poses[0]], K).depth
    d, (u0, v0, u1, v1) = render_model_crop(lib["block"].mesh, poses[0], K)
    np.testing.assert_allclose(d, full[v0:v1, u0:u1], atol=1e-5)
    assert (full > 0).sum() == (d > 0).sum()


def test_class_prior_lets_the_segmenters_belief_and_the_fit_decide_together():
    from cellpose6d.types import Hypothesis, Instance, VerifyScores
    from cellpose6d.verify.depth import best_per_instance, class_prior

    mask = np.zeros((4, 4), bool)
    mask[1:3, 1:3] = True
    open_cls = Instance(mask=mask, obj_ids=["a", "b"], obj_probs=[0.7, 0.3], instance_id=0)
    gt_cls = Instance(mask=mask, obj_ids=["a"], instance_id=1)
    hyps = [Hypothesis("a", np.eye(4), 0.5, 0), Hypothesis("b", np.eye(4), 0.5, 0),
            Hypothesis("a", np.eye(4), 0.5, 1), Hypothesis("b", np.eye(4), 0.5, 1)]
    scores = [VerifyScores(score=0.60), VerifyScores(score=0.70), VerifyScores(score=0.60), VerifyScores(score=0.70)]
    prior = class_prior([open_cls, gt_cls], hyps, 0.2)
    # hand-worked: a 0.60 + 0.2 ln 0.7 = 0.529 beats b 0.70 + 0.2 ln 0.3 = 0.459; instance 1 has one class: no prior
    assert np.allclose(prior, [0.2 * np.log(0.7), 0.2 * np.log(0.3), 0.0, 0.0])
    chosen = best_per_instance(hyps, scores, prior=prior)
    assert [h.obj_id for h, _ in chosen] == ["a", "b"] and chosen[0][1].score == 0.60  # the reported score is the fit's
    assert [h.obj_id for h, _ in best_per_instance(hyps, scores)] == ["b", "b"]  # the fit alone
    assert class_prior([open_cls], hyps[:2], 0.0) is None and class_prior([gt_cls], hyps[2:], 0.2) is None


def test_noisy_instances_are_scored_on_their_averaged_depth(scene):
    frame, insts, lib, poses = scene
    rng = np.random.default_rng(1)
    noisy = frame.depth + rng.normal(0, 0.008, frame.depth.shape).astype(np.float32)  # 8 mm: 2.7x the tolerance's sigma
    noisy[frame.depth == 0] = 0
    nframe = Frame(depth=noisy.astype(np.float32), intrinsics=K, T_base_cam=T_BC)
    plain = DepthVerifier(smooth_px=0)
    smooth = DepthVerifier()  # the default: 3 x 3 at >= 2.5 mm
    h = [Hypothesis("block", poses[0], 1.0, 0)]
    raw, avg = plain.verify(nframe, insts, h, lib)[0], smooth.verify(nframe, insts, h, lib)[0]
    # 3 x 3 means cut the 8 mm to about 2.7 mm, inside the ~6.5 mm tolerance at this depth
    assert raw.inlier_fraction < 0.75 and avg.inlier_fraction > 0.9 and avg.score > raw.score + 0.15
    # a 2 cm shift stays well below the correct pose on the averaged depth
    shifted = smooth.verify(nframe, insts, [Hypothesis("block", poses[0] @ make_pose(np.eye(3), [0.02, 0, 0]), 1.0, 0)],
                            lib)[0]
    assert shifted.score < avg.score - 0.2
    # without the band only the noisy instance's own pixels change; below the floor the frame's depth is used as it is
    vd = DepthVerifier(smooth_band_px=0).verification_depth(nframe, insts)
    outside = ~(insts[0].mask | insts[1].mask)
    assert np.array_equal(vd[outside], noisy[outside]) and not np.array_equal(vd[insts[0].mask], noisy[insts[0].mask])
    # the default band also averages what continues the masks' surfaces, up to 6 px beyond them
    import cv2

    vb = smooth.verification_depth(nframe, insts)
    near = cv2.dilate((insts[0].mask | insts[1].mask).astype(np.uint8), np.ones((13, 13), np.uint8)).astype(bool)
    changed = vb != noisy
    assert (changed & outside).any() and not (changed & ~near).any()
    assert smooth.verification_depth(frame, insts) is frame.depth  # 1.5 mm < 2.5 mm
    with pytest.raises(InputError, match="smooth_px"):
        DepthVerifier(smooth_px=1.5)


def test_continuous_band_grows_across_the_rim_not_onto_a_step_or_a_blocked_pixel():
    from cellpose6d.verify.depth import continuous_band

    depth = np.full((9, 12), 1.0, np.float32)
    depth[:, 8:] = 1.05   # a 5 cm step at column 8 (the jump allowed at 1 m is 14 mm)
    depth[0, 3] = 0.0     # no depth
    mask = np.zeros((9, 12), bool)
    mask[3:6, 3:5] = True
    blocked = np.zeros((9, 12), bool)
    blocked[4, 2] = True  # another instance's pixel
    one = continuous_band(depth, mask, blocked, 1)
    want = mask.copy()
    want[2, 3:5] = want[6, 3:5] = True   # the 4-neighbours of the mask, one ring
    want[3, 2] = want[5, 2] = True
    want[3:6, 5] = True
    assert np.array_equal(one, want)
    far = continuous_band(depth, mask, blocked, 20)
    assert far[:, :8].sum() == 9 * 8 - 1 - 1 and not far[:, 8:].any()  # all of the near plane but the two
    assert not far[0, 3] and not far[4, 2]
    assert np.array_equal(continuous_band(depth, mask, blocked, 0), mask)
    with pytest.raises(InputError, match="smooth_band_px"):
        DepthVerifier(smooth_band_px=-1)

"""FPFH + RANSAC initial poses on clean rendered single parts (symmetry-aware error)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cellpose6d import registry
from cellpose6d.errors import ConfigError
from cellpose6d.eval.metrics import add_or_adds
from cellpose6d.geometry.transforms import make_pose
from cellpose6d.objects.library import load_builtin
from cellpose6d.render.raycast import render_depth
from cellpose6d.types import CameraIntrinsics, Frame, Instance

K = CameraIntrinsics(600.0, 600.0, 319.5, 239.5, 640, 480)


@pytest.fixture(scope="module")
def lib():
    return load_builtin(with_grasps=False)


def view(m, seed):
    T = make_pose(Rotation.random(random_state=seed).as_matrix(), [0.01, -0.02, 0.5])
    depth, ids = render_depth([m.mesh], [T], K)
    return T, Frame(depth=depth.astype(np.float32), intrinsics=K), ids == 0


def err_d(m, Te, Tg):
    """ADD(-S) error as a fraction of the diameter (ADD-S for the symmetric parts)."""
    return add_or_adds(Te[:3, :3], Te[:3, 3], Tg[:3, :3], Tg[:3, 3], m.points, m.adds_symmetric) / m.diameter


@pytest.mark.parametrize("name,seed", [("pipe_tee", 0), ("flange", 1), ("housing", 2)])
def test_fpfh_within_tenth_diameter(lib, name, seed):
    m = lib[name]
    T, frame, mask = view(m, seed)
    est = registry.create("estimator", "fpfh")
    hs = est.estimate(frame, [Instance(mask=mask, obj_ids=[name], instance_id=4)], lib)
    # the best first, then its alternatives (distinct modes, flips), all of this instance and object
    assert hs and all(h.obj_id == name and h.instance_id == 4 for h in hs)
    assert [h.score for h in hs[1:]] == sorted((h.score for h in hs[1:]), reverse=True)
    assert err_d(m, hs[0].T_cam_obj, T) < 0.1
    assert 0.5 < hs[0].score <= 1.0
    R = hs[0].T_cam_obj[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)


def test_fpfh_non_symmetric_part_plain_add(lib):
    # l_bracket has no symmetry: plain ADD; several seeded restarts make it reliable
    m = lib["l_bracket"]
    assert not m.adds_symmetric
    T, frame, mask = view(m, 3)
    h = registry.create("estimator", "fpfh").estimate(frame, [Instance(mask=mask, obj_ids=["l_bracket"])], lib)[0]
    assert err_d(m, h.T_cam_obj, T) < 0.1


def test_fpfh_deterministic(lib):
    m = lib["housing"]
    T, frame, mask = view(m, 5)
    inst = [Instance(mask=mask, obj_ids=["housing"])]
    a = registry.create("estimator", "fpfh", restarts=2).estimate(frame, inst, lib)[0]
    b = registry.create("estimator", "fpfh", restarts=2).estimate(frame, inst, lib)[0]
    # Same RANSAC draws -> the same pose; the polishing ICP's parallel reductions may differ in
    # the last bit between runs (seen: 5.6e-17 in a fresh venv), so compare to machine precision.
    np.testing.assert_allclose(a.T_cam_obj, b.T_cam_obj, rtol=0, atol=1e-12)
    assert a.score == pytest.approx(b.score, abs=1e-12)


def test_fpfh_any_object_gives_one_hypothesis_each(lib):
    m = lib["pipe_tee"]
    T, frame, mask = view(m, 0)
    sub = lib.subset(["pipe_tee", "hex_nut", "flange"])
    hs = registry.create("estimator", "fpfh", restarts=1, hypotheses=1).estimate(
        frame, [Instance(mask=mask, obj_ids=[])], sub)
    assert [h.obj_id for h in hs] == ["pipe_tee", "hex_nut", "flange"]
    # the right object explains the observed points at least as well as a wrong one
    by = {h.obj_id: h for h in hs}
    assert by["pipe_tee"].score >= by["hex_nut"].score


def test_fpfh_too_few_points_score_zero_with_note(lib):
    m = lib["flange"]
    T, frame, mask = view(m, 0)
    tiny = np.zeros_like(mask)
    tiny[tuple(np.argwhere(mask)[:10].T)] = True
    h = registry.create("estimator", "fpfh").estimate(frame, [Instance(mask=tiny, obj_ids=["flange"])], lib)[0]
    assert h.score == 0.0 and any("observed points" in n for n in h.notes)
    empty = np.zeros_like(mask)
    h = registry.create("estimator", "fpfh").estimate(frame, [Instance(mask=empty, obj_ids=["flange"])], lib)[0]
    assert h.score == 0.0


def test_fpfh_bad_params():
    with pytest.raises(ConfigError):
        registry.create("estimator", "fpfh", voxel_frac=2.0)
    with pytest.raises(ConfigError):
        registry.create("estimator", "fpfh", direction="up")
    with pytest.raises(ConfigError):
        registry.create("estimator", "fpfh", restarts=0)

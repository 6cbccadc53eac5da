"""ICP refiners (Open3D point-to-point / point-to-plane / multi-scale, KISS-ICP, none) on a
rendered view of a non-symmetric built-in part: each recovers a 10 deg / 1 cm perturbation."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cellpose6d import registry
from cellpose6d.errors import ConfigError, InputError
from cellpose6d.geometry.rotations import perturb_pose
from cellpose6d.geometry.transforms import backproject, make_pose
from cellpose6d.objects.library import load_builtin
from cellpose6d.refine.icp_kiss import KissICPRefiner
from cellpose6d.refine.icp_open3d import Open3DICPRefiner
from cellpose6d.render.raycast import render_depth
from cellpose6d.types import CameraIntrinsics, Frame, Hypothesis, Instance

K = CameraIntrinsics(600.0, 600.0, 319.5, 239.5, 640, 480)


@pytest.fixture(scope="module")
def lib():
    return load_builtin(with_grasps=False)


@pytest.fixture(scope="module")
def view(lib):
    """(model, T_true, frame, mask): l_bracket 0.5 m in front of the camera, 0.5 mm depth noise."""
    m = lib["l_bracket"]
    T = make_pose(Rotation.from_euler("xyz", [35, -20, 15], degrees=True).as_matrix(), [0.01, -0.015, 0.5])
    depth, ids = render_depth([m.mesh], [T], K)
    rng = np.random.default_rng(0)
    depth = np.where(depth > 0, depth + rng.normal(0, 0.0005, depth.shape), 0).astype(np.float32)
    return m, T, Frame(depth=depth, intrinsics=K), ids == 0


def pose_err(Ta, Tb):
    rot = np.rad2deg(Rotation.from_matrix(Ta[:3, :3] @ Tb[:3, :3].T).magnitude())
    return rot, float(np.linalg.norm(Ta[:3, 3] - Tb[:3, 3]))


REFINERS = {
    "icp-p2p": {},
    "icp-p2l": {},
    "icp-multiscale": {},
    "kiss": {},
    "icp-p2l-tukey": {"kernel": "tukey"},
    "icp-p2l-tensor": {"api": "tensor"},
}


@pytest.mark.parametrize("label", list(REFINERS))
def test_refiner_recovers_perturbation(view, lib, label):
    m, T, frame, mask = view
    name = label if label in registry.REFINERS else "icp-p2l"
    r = registry.create("refiner", name, **REFINERS[label])
    obs = backproject(frame.depth, K, mask)
    for seed in range(2):
        T0 = perturb_pose(T, np.deg2rad(10.0), 0.01, seed)
        assert pose_err(T0, T)[1] == pytest.approx(0.01)
        Tr, fit = r.refine_points(obs, m, T0)
        rot, tr = pose_err(Tr, T)
        assert rot < 2.0 and tr < 0.002, f"{label} seed {seed}: {rot:.2f} deg, {tr * 1e3:.2f} mm"
        assert fit.fitness > 0.9
        assert fit.inlier_rmse < 0.002  # 0.5 mm noise: the fit must be far below the 5 mm inlier gate
        assert fit.iterations >= 1


def test_refine_sets_fit_and_timing(view, lib):
    m, T, frame, mask = view
    inst = Instance(mask=mask, obj_ids=[m.name], instance_id=3)
    h = Hypothesis(obj_id=m.name, T_cam_obj=perturb_pose(T, np.deg2rad(5.0), 0.005, 1), score=0.5, instance_id=3)
    out = Open3DICPRefiner.point_to_plane().refine(frame, [inst], [h], lib)
    assert len(out) == 1 and out[0] is not h
    assert out[0].fit.refiner == "icp-p2l" and out[0].fit.time_ms > 0
    assert pose_err(out[0].T_cam_obj, T)[1] < 0.002
    # the input hypothesis is left untouched
    assert pose_err(h.T_cam_obj, T)[1] == pytest.approx(0.005)


def test_none_returns_input(view, lib):
    m, T, frame, mask = view
    T0 = perturb_pose(T, np.deg2rad(10.0), 0.01, 0)
    r = registry.create("refiner", "none")
    Tr, fit = r.refine_points(backproject(frame.depth, K, mask), m, T0)
    np.testing.assert_array_equal(Tr, T0)
    assert fit.iterations == 0
    Tg, fit_gt = r.refine_points(backproject(frame.depth, K, mask), m, T)
    assert fit_gt.fitness > fit.fitness  # the true pose explains more points


def test_scene_and_model_direction_both_work(view):
    m, T, frame, mask = view
    obs = backproject(frame.depth, K, mask)
    T0 = perturb_pose(T, np.deg2rad(8.0), 0.008, 3)
    for r in (Open3DICPRefiner.point_to_plane(direction="model_to_scene", visible_only=True),
              KissICPRefiner(direction="model_to_scene")):
        rot, tr = pose_err(r.refine_points(obs, m, T0)[0], T)
        assert rot < 3.0 and tr < 0.003, (type(r).__name__, rot, tr)


def test_too_few_points_leaves_pose_with_note(view, lib):
    m, T, frame, mask = view
    tiny = np.zeros_like(mask)
    tiny[tuple(np.argwhere(mask)[:5].T)] = True  # 5 pixels
    inst = Instance(mask=tiny, obj_ids=[m.name], instance_id=0)
    T0 = perturb_pose(T, np.deg2rad(10.0), 0.01, 0)
    for name in ("icp-p2p", "icp-p2l", "icp-multiscale", "kiss"):
        out = registry.create("refiner", name).refine(frame, [inst], [Hypothesis(m.name, T0, 0.4, 0)], lib)[0]
        np.testing.assert_array_equal(out.T_cam_obj, T0)
        assert any("observed points" in n for n in out.notes), (name, out.notes)
        assert out.fit is not None and out.fit.iterations == 0


def test_registry_defaults_and_bad_params():
    for name in ("icp-p2p", "icp-p2l", "icp-multiscale", "kiss"):
        r = registry.create("refiner", name)
        assert r.name == name
    with pytest.raises(ConfigError):
        Open3DICPRefiner.point_to_point(kernel="tukey")  # Open3D: kernels only for point-to-plane
    with pytest.raises(ConfigError):
        Open3DICPRefiner.multi_scale(scales=[0.01, 0.05])  # must decrease
    with pytest.raises(ConfigError):
        KissICPRefiner(direction="sideways")
    with pytest.raises(InputError):
        Open3DICPRefiner.point_to_plane().refine_points(np.zeros((10, 2)), None, np.eye(4))


def test_chain_runs_stages_in_order_and_sums_cost(view, lib):
    m, T, frame, mask = view
    inst = Instance(mask=mask, obj_ids=[m.name], instance_id=0)
    h = Hypothesis(obj_id=m.name, T_cam_obj=perturb_pose(T, np.deg2rad(10.0), 0.01, 2), score=0.5, instance_id=0)
    chain = registry.create("refiner", "chain", stages=["icp-p2p", {"name": "icp-p2l", "params": {}}])
    assert chain.name == "icp-p2p+icp-p2l"
    first = registry.create("refiner", "icp-p2p").refine(frame, [inst], [h], lib)[0]
    out = chain.refine(frame, [inst], [h], lib)[0]
    assert pose_err(out.T_cam_obj, T)[1] < 0.002
    assert out.fit.refiner == "icp-p2p+icp-p2l"
    assert out.fit.iterations > first.fit.iterations  # both stages' iterations counted
    with pytest.raises(ConfigError):
        registry.create("refiner", "chain", stages=[{"params": {}}])


def test_kiss_survives_float32_rotation(view, lib):
    """Network poses are orthogonal only to float32 precision; Sophus inside KISS-ICP would
    abort the whole process on them unless the refiner re-projects onto SO(3)."""
    m, T, frame, mask = view
    T0 = perturb_pose(T, np.deg2rad(5.0), 0.005, 3)
    T0[:3, :3] = T0[:3, :3].astype(np.float32).astype(np.float64) + 1e-7
    Tr, fit = KissICPRefiner().refine_points(backproject(frame.depth, K, mask), m, T0)
    assert pose_err(Tr, T)[1] < 0.002 and fit.iterations >= 1

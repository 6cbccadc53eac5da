"""LearnedRefiner behaviour: interchangeable with the ICP refiners, batching, notes, checkpoint
ties to its estimator. (Learning itself: test_train_learning.py.)"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cellpose6d import registry
from cellpose6d.data.bop import gt_instances
from cellpose6d.errors import CheckpointError
from cellpose6d.estimate.crops import CropConfig
from cellpose6d.estimate.pixelfusion import PixelFusionEstimator, PixelFusionNet
from cellpose6d.geometry.rotations import perturb_pose, random_rotations
from cellpose6d.refine.base import Refiner
from cellpose6d.refine.learned import LearnedRefiner, PoseRefineNet, refine_iterations
from cellpose6d.weights import FORMAT_REFINER, save_checkpoint
from cellpose6d.train.loop import ObjectTensors
from cellpose6d.train.toy import crop_net_meta, tiny_pixelfusion_kwargs, tiny_refiner_kwargs, toy_library, toy_samples
from cellpose6d.types import Hypothesis

torch.set_num_threads(1)
CROP = CropConfig(crop_size=32, num_points=64, min_points=16)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("ref")
    lib = toy_library()
    kw = {"num_objects": 2, "num_points": 64, "crop_size": 32, **tiny_pixelfusion_kwargs()}
    torch.manual_seed(0)
    net = PixelFusionNet(**kw)
    save_checkpoint(d / "est.pt", net.state_dict(), crop_net_meta(PixelFusionNet, "pixelfusion", "rgbd", lib, kw, CROP))
    est = PixelFusionEstimator.rgbd(weights=d / "est.pt", num_threads=None)
    rk = {"num_objects": 2, "emb_dim": net.emb_dim, **tiny_refiner_kwargs()}
    refnet = PoseRefineNet(**rk)
    refnet.set_model_points(ObjectTensors.from_models(list(lib)).points[:, :500])
    meta = {"format": FORMAT_REFINER, "architecture": "pose-refine-net", "objects": lib.names,
            "base_estimator": "pixelfusion-rgbd", "base_weights": "est.pt", "base_key": est.key, "net_kwargs": rk}
    save_checkpoint(d / "ref.pt", refnet.state_dict(), meta)
    return dict(d=d, lib=lib, est=est, refnet=refnet, meta=meta, samples=toy_samples(lib, 3, seed=11))


def _hyps(sample, lib, rng, rot=math.radians(10), trans=0.005):
    insts, _ = gt_instances(sample, lib)
    hyps = [Hypothesis(lib[g.obj_id].name, perturb_pose(g.T_cam_obj, rot, trans, rng), 0.5, k, estimator="x")
            for k, g in enumerate(sample.gt)]
    return insts, hyps


def test_registry_and_interface(setup):
    ref = registry.create("refiner", "learned", weights=setup["d"] / "ref.pt", num_threads=None)
    assert isinstance(ref, Refiner) and ref.name == "learned" and ref.iterations == 2
    assert registry.stage_class(registry.resolve("refiner", "learned")).uses_device


def test_untrained_refiner_is_identity_and_reports_fit(setup):
    lib = setup["lib"]
    ref = LearnedRefiner(weights=setup["d"] / "ref.pt", num_threads=None)
    s = setup["samples"][0]
    insts, hyps = _hyps(s, lib, np.random.default_rng(0))
    out = ref.refine(s.frame, insts, hyps, lib)
    assert len(out) == len(hyps)
    for h0, h1 in zip(hyps, out):
        assert h1 is not h0 and np.allclose(h0.T_cam_obj, h1.T_cam_obj, atol=1e-5)
        assert h1.fit.refiner == "learned" and 0 <= h1.fit.fitness <= 1 and h1.fit.time_ms > 0


def test_refined_pose_that_fits_worse_is_not_kept(setup):
    """The fit guard (alone: the verify guard off): a refinement that moves the pose off the
    observed points (here a refiner whose residual is a 3 cm shift) leaves the incoming pose,
    with a note; without the guard the shifted pose is returned."""
    lib, s = setup["lib"], setup["samples"][0]
    insts, hyps = _hyps(s, lib, np.random.default_rng(1), rot=math.radians(2), trans=0.001)

    def shifted(ref):
        def refine_tensors(points, centroid, emb, obj_idx, T_init, iterations=None):
            T = np.array(T_init, dtype=np.float64, copy=True)
            T[:, :3, 3] += np.array([0.03, 0.0, 0.0])
            return T
        ref.refine_tensors = refine_tensors
        return ref

    kw = dict(weights=setup["d"] / "ref.pt", num_threads=None, verify_guard=False)
    guarded, plain = shifted(LearnedRefiner(**kw)), shifted(LearnedRefiner(**kw, keep_better_fit=False))
    for h0, g, p in zip(hyps, guarded.refine(s.frame, insts, hyps, lib), plain.refine(s.frame, insts, hyps, lib)):
        assert np.allclose(g.T_cam_obj, h0.T_cam_obj) and any("kept the incoming pose" in n for n in g.notes)
        assert np.allclose(p.T_cam_obj[:3, 3] - h0.T_cam_obj[:3, 3], [0.03, 0.0, 0.0])
        assert g.fit.fitness > p.fit.fitness


def test_uses_estimator_cache_or_recomputes_features(setup):
    """Hypotheses from the tied estimator carry its crop features; others (e.g. FPFH) get them
    recomputed: both paths give the same refined pose for the same starting pose."""
    lib, est = setup["lib"], setup["est"]
    refnet = PoseRefineNet(**setup["meta"]["net_kwargs"])
    refnet.load_state_dict(setup["refnet"].state_dict())
    with torch.no_grad():
        refnet.icp_gain.fill_(1.0)    # a refiner that moves poses (one robust ICP-like step)
    ref = LearnedRefiner(net=refnet, estimator=est, meta=setup["meta"], num_threads=None)
    s = setup["samples"][1]
    insts, _ = gt_instances(s, lib)
    from_est = est.estimate(s.frame, insts, lib)
    foreign = [Hypothesis(h.obj_id, h.T_cam_obj, h.score, h.instance_id, estimator="fpfh") for h in from_est]
    a = ref.refine(s.frame, insts, from_est, lib)
    b = ref.refine(s.frame, insts, foreign, lib)
    for x, y, h in zip(a, b, from_est):
        assert np.allclose(x.T_cam_obj, y.T_cam_obj, atol=1e-4)
        assert not np.allclose(x.T_cam_obj, h.T_cam_obj, atol=1e-4)


def test_unknown_object_and_missing_instance_are_noted(setup):
    lib = setup["lib"]
    ref = LearnedRefiner(weights=setup["d"] / "ref.pt", num_threads=None)
    s = setup["samples"][0]
    insts, hyps = _hyps(s, lib, np.random.default_rng(1))
    hyps[0].obj_id = "something_else"
    hyps.append(Hypothesis(lib.names[0], np.eye(4), 0.3, 99))
    out = ref.refine(s.frame, insts, hyps, lib)
    assert "not in the refiner's objects" in out[0].notes[-1]
    assert "no instance" in out[-1].notes[-1] and np.array_equal(out[-1].T_cam_obj, np.eye(4))


def test_refiner_checkpoint_tied_to_its_estimator(setup, tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        LearnedRefiner(weights=tmp_path / "nope.pt")
    other = tmp_path / "est2.pt"
    blob = torch.load(setup["d"] / "est.pt", weights_only=True)
    blob["state_dict"] = {k: v + 0.01 if v.is_floating_point() else v for k, v in blob["state_dict"].items()}
    torch.save(blob, other)
    with pytest.raises(CheckpointError, match="trained on estimator weights"):
        LearnedRefiner(weights=setup["d"] / "ref.pt", estimator_weights=other)
    with pytest.raises(CheckpointError, match="format"):       # an estimator file is not a refiner
        LearnedRefiner(weights=setup["d"] / "est.pt")


def test_planted_exact_displacements_through_the_refiner_give_the_true_pose(setup):
    """The observed points are a 4 x 4 x 4 grid of model points (1 cm spacing) seen at a true
    pose T_true = T_init @ T_delta, with T_delta a 2 deg / 1.5 mm residual. A dense head whose
    learned correction is zero (the untrained output layer) and whose gain is 1 displaces each
    point exactly onto its model point (the nearest one, as the residual moves points < 5 mm),
    so one iteration through the real refiner gives T_true, and a second one keeps it."""
    grid = torch.stack(torch.meshgrid(*[torch.arange(4.0) * 0.01 - 0.015] * 3, indexing="ij"), -1).reshape(-1, 3)
    rk = {**setup["meta"]["net_kwargs"], "n_model_points": len(grid)}
    refnet = PoseRefineNet(**rk)
    refnet.set_model_points(grid.expand(2, -1, -1))
    with torch.no_grad():
        refnet.icp_gain.fill_(1.0)
    ref = LearnedRefiner(net=refnet, estimator=setup["est"], meta={**setup["meta"], "net_kwargs": rk}, num_threads=None)
    a = math.radians(2.0)
    T_delta = np.eye(4)
    T_delta[:3, :3] = [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]   # about y
    T_delta[:3, 3] = [0.001, -0.001, 0.0005]
    T_init = np.eye(4)
    T_init[:3, :3] = random_rotations(1, 4)[0]
    T_init[:3, 3] = [0.05, -0.02, 0.6]
    T_true = T_init @ T_delta
    cam = grid.double().numpy() @ T_true[:3, :3].T + T_true[:3, 3]
    centroid = cam.mean(0)
    pts = torch.from_numpy((cam - centroid).astype(np.float32))[None]
    emb = torch.zeros(1, len(grid), refnet.emb_dim)
    for obj in (0, 1):
        for M in (1, 2):
            T = ref.refine_tensors(pts, torch.from_numpy(centroid)[None], emb, torch.tensor([obj]), T_init[None], M)[0]
            np.testing.assert_allclose(T[:3, :3], T_true[:3, :3], atol=2e-5)
            np.testing.assert_allclose(T[:3, 3], T_true[:3, 3], atol=2e-6)
    # without the planted displacements (gain 0) the refiner leaves the pose where it was
    with torch.no_grad():
        refnet.icp_gain.fill_(0.0)
    T0 = ref.refine_tensors(pts, torch.from_numpy(centroid)[None], emb, torch.tensor([0]), T_init[None], 1)[0]
    np.testing.assert_allclose(T0, T_init, atol=1e-5)


def test_refine_iterations_composes_residuals():
    """With a global head predicting a fixed residual, M iterations compose it M times (eq. 4)."""
    net = PoseRefineNet(1, 8, head="global", **tiny_refiner_kwargs())
    with torch.no_grad():
        net.out.bias.copy_(torch.tensor([math.cos(0.05), 0, 0, math.sin(0.05), 0.01, 0, 0]))
    R0, t0 = torch.eye(3)[None], torch.zeros(1, 3)
    with torch.no_grad():
        R, t = refine_iterations(net, torch.randn(1, 20, 3) * 0.02, torch.zeros(1, 20, 8), torch.tensor([0]), R0, t0, 3)
    ang = math.atan2(float(R[0, 1, 0]), float(R[0, 0, 0]))
    assert math.isclose(ang, 0.3, abs_tol=1e-4)        # 3 x 0.1 rad about z
    assert 0.002 < float(t.norm()) < 0.0031      # 3 x 1 mm (0.01 / point_scale), rotated along


def test_thread_count_is_the_refiners_own_and_restored(setup, tmp_path):
    """Building the refiner (or failing to) leaves torch's thread count alone; refine() runs on
    ``num_threads`` and restores the caller's count."""
    lib = setup["lib"]
    before = torch.get_num_threads()
    with pytest.raises(CheckpointError):
        LearnedRefiner(weights=tmp_path / "nope.pt", num_threads=3)
    ref = LearnedRefiner(weights=setup["d"] / "ref.pt", num_threads=3)
    assert torch.get_num_threads() == before
    seen = []
    run = ref.refine_tensors
    ref.refine_tensors = lambda *a, **k: (seen.append(torch.get_num_threads()), run(*a, **k))[1]
    s = setup["samples"][0]
    insts, hyps = _hyps(s, lib, np.random.default_rng(0))
    ref.refine(s.frame, insts, hyps, lib)
    assert seen and set(seen) == {3} and torch.get_num_threads() == before

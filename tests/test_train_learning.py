"""Real learning on a tiny 2-object toy set (CI-sized): the pixel-wise fusion estimator's loss falls and
its held-out pose error shrinks; the learned refiner then reduces a known perturbation;
training is deterministic and resumable."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from cellpose6d.data.bop import gt_instances
from cellpose6d.estimate.crops import CropConfig
from cellpose6d.estimate.pixelfusion import PixelFusionEstimator, PixelFusionNet
from cellpose6d.eval.metrics import add_or_adds
from cellpose6d.geometry.rotations import perturb_pose
from cellpose6d.refine.learned import LearnedRefiner, PoseRefineNet
from cellpose6d.train.data import AugmentConfig, CropDataset, patches_from_samples
from cellpose6d.train.loop import ObjectTensors, TrainConfig, evaluate_estimator, evaluate_refiner, train_estimator, train_refiner
from cellpose6d.train.toy import crop_net_meta, tiny_pixelfusion_kwargs, tiny_refiner_kwargs, toy_datasets, toy_library, toy_samples

torch.set_num_threads(1)
CROP = CropConfig(crop_size=32, num_points=64, min_points=16, depth_window_m=0.08)


def _meta(lib, net_kwargs):
    return crop_net_meta(PixelFusionNet, "pixelfusion", "rgbd", lib, net_kwargs, CROP)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    """Toy library, train/val datasets, and an estimator trained for a few epochs."""
    ts = toy_datasets(CROP, "rgbd")
    lib, samples, train_ds, val_ds, objs = ts.library, ts.samples, ts.train_ds, ts.val_ds, ts.objs
    kw = {"num_objects": 2, "num_points": CROP.num_points, "crop_size": CROP.crop_size,
          **tiny_pixelfusion_kwargs()}
    torch.manual_seed(0)
    net = PixelFusionNet(**kw)
    before = evaluate_estimator(net, val_ds, objs, lib.names)
    out = tmp_path_factory.mktemp("est")
    cfg = TrainConfig(epochs=15, batch_size=8, lr=2e-3, loss_points=64, progress=False, refiner_epochs=8,
                      refiner_lr=2e-3, perturb_rot_deg=15, perturb_trans_frac=0.05)
    meta = train_estimator(net, _meta(lib, kw), train_ds, val_ds, objs, cfg, out / "est.pt", log=lambda m: None)
    est = PixelFusionEstimator(weights=out / "est.pt", modality="rgbd", num_threads=None)
    return dict(lib=lib, samples=samples, train_ds=train_ds, val_ds=val_ds, objs=objs, before=before, meta=meta,
                est=est, cfg=cfg, out=out, n_val=ts.n_val)


def test_estimator_loss_falls_and_heldout_error_shrinks(toy):
    hist = toy["meta"]["history"]
    assert min(h["loss"] for h in hist[-3:]) < 0.9 * hist[0]["loss"]
    after = evaluate_estimator(toy["est"].net, toy["val_ds"], toy["objs"], toy["lib"].names)
    before = toy["before"]
    assert toy["n_val"] >= 10
    # 15 short epochs on ~70 instances: the translation is learned, rotation only begins to be.
    assert after["mean_add_m"] < 0.85 * before["mean_add_m"], (before, after)
    assert after["mean_te_m"] < 0.6 * before["mean_te_m"], (before, after)


def test_trained_estimator_through_estimate_api(toy):
    """The public estimate() on held-out frames gives the same order of error as the training eval."""
    lib, est = toy["lib"], toy["est"]
    errs, te = [], []
    for s in toy["samples"][-8:]:
        insts, _ = gt_instances(s, lib)
        hyps = est.estimate(s.frame, insts, lib)
        assert [h.instance_id for h in hyps] == list(range(len(s.gt)))
        for h, g in zip(hyps, s.gt):
            m = lib[g.obj_id]
            assert 0 < h.score < 1 and np.allclose(h.T_cam_obj[:3, :3] @ h.T_cam_obj[:3, :3].T, np.eye(3), atol=1e-5)
            errs.append(add_or_adds(h.T_cam_obj[:3, :3], h.T_cam_obj[:3, 3], g.T_cam_obj[:3, :3], g.T_cam_obj[:3, 3],
                                    m.points, m.adds_symmetric))
            te.append(np.linalg.norm(h.T_cam_obj[:3, 3] - g.T_cam_obj[:3, 3]))
    assert np.mean(errs) < 0.85 * toy["before"]["mean_add_m"]
    assert np.mean(te) < 0.6 * toy["before"]["mean_te_m"]


@pytest.fixture(scope="module")
def refiner(toy):
    lib, est = toy["lib"], toy["est"]
    torch.manual_seed(1)
    rk = {"num_objects": 2, "emb_dim": est.net.emb_dim, **tiny_refiner_kwargs()}
    refnet = PoseRefineNet(**rk)
    rmeta = {"format": "cellpose6d-refiner/1", "architecture": "pose-refine-net", "objects": lib.names,
             "base_estimator": "pixelfusion-rgbd", "base_weights": "est.pt", "base_key": est.key, "net_kwargs": rk}
    untrained = LearnedRefiner(net=PoseRefineNet(**rk), estimator=est, meta=rmeta, num_threads=None)
    meta = train_refiner(refnet, est.net, rmeta, toy["train_ds"], toy["val_ds"], toy["objs"], toy["cfg"],
                         toy["out"] / "ref.pt", log=lambda m: None)
    return dict(meta=meta, untrained=untrained,
                trained=LearnedRefiner(weights=toy["out"] / "ref.pt", num_threads=None))


def test_refiner_reduces_known_perturbation(toy, refiner):
    ref = refiner["trained"]
    pert = (math.radians(15), 0.05)
    r = evaluate_refiner(ref.net, toy["est"].net, toy["val_ds"], toy["objs"], toy["lib"].names, (0, 2),
                         perturb=pert, seed=3)
    assert r["iters_2"]["mean_add_m"] < 0.75 * r["iters_0"]["mean_add_m"], r


def test_refiner_through_refine_api_on_perturbed_gt(toy, refiner):
    """Refiner interface (as the pipeline calls it) on held-out frames with perturbed GT poses."""
    lib = toy["lib"]
    rng = np.random.default_rng(5)
    before, after, untouched = [], [], []
    for s in toy["samples"][-10:]:
        insts, _ = gt_instances(s, lib)
        from cellpose6d.types import Hypothesis

        hyps = [Hypothesis(lib[g.obj_id].name, perturb_pose(g.T_cam_obj, math.radians(12), 0.004, rng), 0.5, k,
                           estimator="test") for k, g in enumerate(s.gt)]
        out = refiner["trained"].refine(s.frame, insts, hyps, lib)
        same = refiner["untrained"].refine(s.frame, insts, hyps, lib)
        for h0, h1, h2, g in zip(hyps, out, same, s.gt):
            m = lib[g.obj_id]
            e = lambda T: add_or_adds(T[:3, :3], T[:3, 3], g.T_cam_obj[:3, :3], g.T_cam_obj[:3, 3], m.points, False)
            before.append(e(h0.T_cam_obj))
            after.append(e(h1.T_cam_obj))
            untouched.append(e(h2.T_cam_obj))
            assert h1.fit is not None and h1.fit.refiner == "learned"
            # fewer kept iterations only where a guard stopped the refinement, and then it says so
            assert h1.fit.iterations == 2 or any("depth worse" in n or "kept the incoming pose" in n for n in h1.notes)
    assert np.allclose(before, untouched, atol=1e-6)   # the untrained refiner starts at the identity residual
    assert np.mean(after) < 0.8 * np.mean(before), (np.mean(before), np.mean(after))


def _tiny_run(tmp: Path, epochs: int, resume: bool = False):
    lib = toy_library()
    samples = toy_samples(lib, 10, seed=2)
    patches = patches_from_samples(samples, {m.obj_id: i for i, m in enumerate(lib)}, CROP)
    ds = CropDataset(patches, CROP, "depth", AugmentConfig(), seed=4)
    kw = {"num_objects": 2, "num_points": CROP.num_points, "crop_size": CROP.crop_size, **tiny_pixelfusion_kwargs()}
    torch.manual_seed(0)
    net = PixelFusionNet(**kw)
    cfg = TrainConfig(epochs=epochs, batch_size=4, max_steps_per_epoch=2, loss_points=32, progress=False, seed=4)
    meta = _meta(lib, kw) | {"modality": "depth"}
    train_estimator(net, meta, ds, None, ObjectTensors.from_models(list(lib)), cfg, tmp / "e.pt", resume=resume,
                    log=lambda m: None)
    return torch.load(tmp / "e_last.pt", weights_only=True)["state_dict"]


def test_training_is_deterministic_and_resume_matches(tmp_path):
    a = _tiny_run(tmp_path / "a", 2)
    b = _tiny_run(tmp_path / "b", 2)
    _tiny_run(tmp_path / "c", 1)
    c = _tiny_run(tmp_path / "c", 2, resume=True)
    for k in a:
        assert torch.equal(a[k], b[k]), k
        assert torch.equal(a[k], c[k]), k

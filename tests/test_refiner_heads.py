"""The learned refiner's two heads: ``learned`` (dense: per-point displacements + weighted
Kabsch) and ``learned-global`` (the papers' regressed residual pose). Selection by name,
loading, a tiny training of the global head, and the fit and verify guards on hand-set residuals."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cellpose6d import registry
from cellpose6d.data.bop import gt_instances
from cellpose6d.errors import CheckpointError, ConfigError
from cellpose6d.estimate.crops import CropConfig
from cellpose6d.estimate.pixelfusion import PixelFusionEstimator, PixelFusionNet
from cellpose6d.refine.learned import LearnedRefiner, PoseRefineNet
from cellpose6d.train.loop import ObjectTensors
from cellpose6d.verify.depth import DepthVerifier
from cellpose6d.train.toy import crop_net_meta, tiny_pixelfusion_kwargs, tiny_refiner_kwargs, toy_datasets
from cellpose6d.types import Hypothesis
from cellpose6d.weights import FORMAT_REFINER, save_checkpoint

torch.set_num_threads(1)
CROP = CropConfig(crop_size=32, num_points=64, min_points=16)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """Toy data, an (untrained, fixed) tiny estimator, and the meta of refiners tied to it."""
    d = tmp_path_factory.mktemp("heads")
    ts = toy_datasets(CROP, "rgbd", n_frames=40, seed=0)
    lib = ts.library
    kw = {"num_objects": 2, "num_points": CROP.num_points, "crop_size": CROP.crop_size, **tiny_pixelfusion_kwargs()}
    torch.manual_seed(0)
    net = PixelFusionNet(**kw)
    save_checkpoint(d / "est.pt", net.state_dict(), crop_net_meta(PixelFusionNet, "pixelfusion", "rgbd", lib, kw, CROP))
    est = PixelFusionEstimator.rgbd(weights=d / "est.pt", num_threads=None)

    def meta(head):
        rk = {"num_objects": 2, "emb_dim": net.emb_dim, **tiny_refiner_kwargs(), "head": head}
        return {"format": FORMAT_REFINER, "architecture": "pose-refine-net", "objects": lib.names,
                "base_estimator": "pixelfusion-rgbd", "base_weights": "est.pt", "base_key": est.key, "net_kwargs": rk}

    return dict(d=d, ts=ts, lib=lib, est=est, meta=meta)


def _global_net(setup, shift_m=0.0):
    """A global-head refiner whose residual is the identity rotation and an object-frame
    translation of ``shift_m`` along x (set in the output bias, the weights zero)."""
    m = setup["meta"]("global")
    net = PoseRefineNet(**m["net_kwargs"])
    net.set_model_points(ObjectTensors.from_models(list(setup["lib"])).points[:, :500])
    with torch.no_grad():
        net.out.bias.view(2, 7)[:, 4] = shift_m * net.point_scale
    return net, m


def test_global_head_selected_by_name_and_loads_its_weights(setup, tmp_path):
    net, meta = _global_net(setup, shift_m=0.002)
    save_checkpoint(setup["d"] / "g.pt", net.state_dict(), meta)
    ref = registry.create("refiner", "learned-global", weights=setup["d"] / "g.pt", num_threads=None)
    assert isinstance(ref, LearnedRefiner) and ref.name == "learned-global" and ref.net.head_type == "global"
    for k, v in net.state_dict().items():
        assert torch.equal(ref.net.state_dict()[k], v), k
    assert float(ref.net.out.bias.detach().view(2, 7)[1, 4]) == pytest.approx(0.02)
    # The dense name refuses global weights and the global name dense ones.
    with pytest.raises(CheckpointError, match="'global'-head refiner; 'learned' needs"):
        registry.create("refiner", "learned", weights=setup["d"] / "g.pt", num_threads=None)
    dm = setup["meta"]("dense")
    save_checkpoint(setup["d"] / "dense.pt", PoseRefineNet(**dm["net_kwargs"]).state_dict(), dm)
    assert registry.create("refiner", "learned", weights=setup["d"] / "dense.pt", num_threads=None).name == "learned"
    with pytest.raises(CheckpointError, match="'dense'-head refiner; 'learned-global' needs"):
        registry.create("refiner", "learned-global", weights=setup["d"] / "dense.pt", num_threads=None)
    with pytest.raises(ConfigError, match="head"):
        registry.create("refiner", "learned-global", weights=setup["d"] / "g.pt", head="dense")
    with pytest.raises(ConfigError, match="head must be one of"):
        LearnedRefiner(weights=setup["d"] / "g.pt", head="pointwise")


def _toy_batch(objs, gen, n_points=64, shift_m=None):
    """A batch of the toy parts seen whole: each sample is 64 of its object's model points at a
    random pose (R_gt, t_gt) in the crop's centred frame, 0.5 mm noise, and a start pose off by
    a pure translation (random direction; length ``shift_m`` or uniform in 0..12 mm), so that
    the start's ADD is exactly that length. Returns (points, obj_idx, R0, t0, R_gt, t_gt)."""
    from cellpose6d.train.loop import random_rotations_torch

    B = 16
    oi = torch.randint(0, 2, (B,), generator=gen)
    sel = torch.randperm(objs.points.shape[1], generator=gen)[:n_points]
    R = random_rotations_torch(B, math.pi, gen)
    t = (torch.rand(B, 3, generator=gen) - 0.5) * 0.04
    pts = torch.einsum("bij,bnj->bni", R, objs.points[oi][:, sel]) + t.unsqueeze(1)
    pts = pts + 0.0005 * torch.randn(pts.shape, generator=gen)
    d = torch.randn(B, 3, generator=gen)
    d = d / d.norm(dim=-1, keepdim=True)
    length = torch.full((B, 1), shift_m) if shift_m is not None else 0.012 * torch.rand(B, 1, generator=gen)
    return pts, oi, R, t + d * length, R, t


def test_tiny_trained_global_refiner_reduces_a_known_translation_error(setup):
    """The global head trained with the refiner's own loss (``refine_step_losses``, two
    unrolled iterations, Adam at the refiner's learning rate 5e-4) for 300 steps on whole toy
    parts whose start poses are off by a translation of 0..12 mm. On fresh draws off by
    exactly 8 mm (ADD = 8 mm by construction; the untrained head, an identity residual,
    leaves exactly 8 mm), two iterations bring the mean translation error below 6.4 mm
    (80 %): the residual is regressed from the pose-corrected points, whose mean is the
    model centroid minus it. (The regressed head learns slowly: about 5.7 mm here, where the
    dense head's nearest-model-point offsets would give the answer at once.)"""
    from cellpose6d.refine.learned import refine_iterations
    from cellpose6d.train.loop import refine_step_losses

    objs = setup["ts"].objs
    net, meta = _global_net(setup)
    untrained = PoseRefineNet(**meta["net_kwargs"]).eval()
    emb = torch.zeros(16, 64, meta["net_kwargs"]["emb_dim"])
    gen = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    opt = torch.optim.Adam(net.parameters(), lr=5e-4)
    net.train()
    for _ in range(300):
        pts, oi, R0, t0, Rg, tg = _toy_batch(objs, gen)
        mp = objs.sample(oi, 64, gen)
        losses, _, _ = refine_step_losses(net, emb, pts, oi, R0, t0, Rg, tg, mp, objs, 2)
        opt.zero_grad()
        torch.stack(losses).sum().backward()
        opt.step()
    net.eval()
    test_gen = torch.Generator().manual_seed(99)
    before, after, same = [], [], []
    with torch.no_grad():
        for _ in range(4):
            pts, oi, R0, t0, Rg, tg = _toy_batch(objs, test_gen, shift_m=0.008)
            _, t1 = refine_iterations(net, pts, emb, oi, R0, t0, 2)
            _, t2 = refine_iterations(untrained, pts, emb, oi, R0, t0, 2)
            before += (t0 - tg).norm(dim=-1).tolist()
            after += (t1 - tg).norm(dim=-1).tolist()
            same += (t2 - tg).norm(dim=-1).tolist()
    assert np.allclose(before, 0.008, atol=1e-6) and np.allclose(same, 0.008, atol=1e-6)
    assert np.mean(after) < 0.8 * 0.008, (np.mean(before), np.mean(after))


def test_fit_guard_rejects_a_step_that_raises_the_fit_residual(setup):
    """A global head whose residual is a 2 mm object-frame x shift, from the GT poses of a
    toy frame (1 mm depth noise). With a 2 cm inlier distance every observed point is an
    inlier before and after (fitness 1 both), but the inlier RMSE grows: the guard keeps the
    incoming pose with a note. Unguarded, two iterations move the pose by exactly
    2 x 2 mm along the object's x axis in the camera frame (R[:, 0])."""
    lib = setup["lib"]
    net, meta = _global_net(setup, shift_m=0.002)
    kw = dict(net=net, estimator=setup["est"], meta=meta, head="global", num_threads=None, inlier_dist=0.02,
              verify_guard=False)
    guarded, plain = LearnedRefiner(**kw), LearnedRefiner(**kw, keep_better_fit=False)
    s = setup["ts"].samples[-1]
    insts, _ = gt_instances(s, lib)
    hyps = [Hypothesis(lib[g.obj_id].name, g.T_cam_obj.copy(), 0.5, k) for k, g in enumerate(s.gt)]
    for h0, g, p in zip(hyps, guarded.refine(s.frame, insts, hyps, lib), plain.refine(s.frame, insts, hyps, lib)):
        R = h0.T_cam_obj[:3, :3]
        assert np.allclose(p.T_cam_obj[:3, 3] - h0.T_cam_obj[:3, 3], 0.004 * R[:, 0], atol=1e-6)
        assert np.allclose(p.T_cam_obj[:3, :3], R, atol=1e-6)
        assert g.fit.fitness == p.fit.fitness == 1.0
        assert g.fit.inlier_rmse < p.fit.inlier_rmse
        assert np.array_equal(g.T_cam_obj, h0.T_cam_obj) and any("kept the incoming pose" in n for n in g.notes)
        assert g.fit.iterations == 0


def test_verify_guard_keeps_a_step_that_explains_the_depth_better_and_rejects_a_worse_one(setup):
    """A global head whose residual is a 1 cm object-frame x shift, M = 2, from poses 1 cm
    off the GT along -x (toy frame, 1 mm depth noise). Iteration 1 moves each pose onto the
    GT (the depth-verification score rises: kept); iteration 2 moves it 1 cm past the GT
    (the score falls: rejected), so the guarded refiner returns the GT pose after one
    iteration, with a note. Unguarded, the pose ends 1 cm past the GT. From the GT pose
    itself the first step is already worse: the pose is returned unchanged."""
    lib, s = setup["lib"], setup["ts"].samples[-1]
    net, meta = _global_net(setup, shift_m=0.01)
    kw = dict(net=net, estimator=setup["est"], meta=meta, head="global", num_threads=None)
    guarded, plain = LearnedRefiner(**kw), LearnedRefiner(**kw, verify_guard=False)
    insts, _ = gt_instances(s, lib)
    back = np.eye(4)
    back[0, 3] = -0.01
    off = [Hypothesis(lib[g.obj_id].name, g.T_cam_obj @ back, 0.5, k) for k, g in enumerate(s.gt)]
    at_gt = [Hypothesis(lib[g.obj_id].name, g.T_cam_obj.copy(), 0.5, k) for k, g in enumerate(s.gt)]
    verifier = DepthVerifier()
    runs = (guarded.refine(s.frame, insts, off, lib), plain.refine(s.frame, insts, off, lib),
            guarded.refine(s.frame, insts, at_gt, lib))
    for g, h0, a, p, h1, b in zip(s.gt, off, runs[0], runs[1], at_gt, runs[2]):
        def score(T):
            return verifier.score_pose(s.frame.depth, s.frame.intrinsics, lib[g.obj_id], T, g.mask_visib).score

        past = g.T_cam_obj @ np.linalg.inv(back)
        assert score(h0.T_cam_obj) < score(g.T_cam_obj) and score(past) < score(g.T_cam_obj)   # the hand-made case
        np.testing.assert_allclose(a.T_cam_obj, g.T_cam_obj, atol=1e-5)
        assert a.fit.iterations == 1 and any("iteration 2 explained the depth worse" in n for n in a.notes)
        np.testing.assert_allclose(p.T_cam_obj, past, atol=1e-5)
        assert p.fit.iterations == 2 and not any("depth worse" in n for n in p.notes)
        assert np.array_equal(b.T_cam_obj, h1.T_cam_obj) and b.fit.iterations == 0
        assert any("iteration 1 explained the depth worse" in n for n in b.notes)


_CHECK_FRAMES: dict[tuple, list] = {}


def _check_frames(lib, look: str, min_visib: float, frames: int) -> list:
    """The manifests' check frames (seed CHECK_SEED), rendered once for every shipped refiner
    that was checked on the same ones (the frames are only read)."""
    from cellpose6d.train.run import DataSpec, check_samples

    key = (look, min_visib, frames)
    if key not in _CHECK_FRAMES:
        _CHECK_FRAMES[key] = check_samples(DataSpec(synth=1, look=look, min_visib=min_visib), lib, frames)
    return _CHECK_FRAMES[key]


@pytest.mark.parametrize("name", ["pixelfusion-rgbd", "pixelfusion-depth", "cgaf-rgbd", "cgaf-depth", "dmg6d-depth"])
def test_shipped_global_refiner_reproduces_its_manifest(name):
    """The shipped global-head refiner loads by its registry name for its estimator and gives
    its manifest's check figure again (the same fresh frames, seed CHECK_SEED)."""
    import json

    from cellpose6d.estimate.crops import repo_weights_dir
    from cellpose6d.objects.library import load_builtin
    from cellpose6d.train.validate import evaluate_frames
    from cellpose6d.weights import fingerprint

    d = repo_weights_dir()
    r, m = d / f"{name}-refiner-global.pt", d / f"{name}.manifest.json"
    if not (r.is_file() and m.is_file()):
        pytest.skip(f"no shipped global-head refiner for {name}")
    man = json.loads(m.read_text())["refiner_global"]
    assert fingerprint(r) == man["refiner_sha256_16"] and r.stat().st_size < 10e6
    lib = load_builtin(with_grasps=False)
    est = registry.create("estimator", name, num_threads=None)
    assert est.key == man["estimator_sha256_16"]
    ref = registry.create("refiner", "learned-global", base=name, num_threads=None)
    assert ref.net.head_type == "global" and ref.name == "learned-global"
    chk = man["check"]
    frames = _check_frames(lib, chk["look"], chk["min_visib"], chk["frames"])
    again = evaluate_frames(est, {ref.name: ref}, lib, frames, chk["min_visib"])
    for stage, v in chk["results"].items():
        assert abs(again[stage]["add(s)_0.1d"] - v["add(s)_0.1d"]) <= 0.03, (stage, again[stage], v)


def test_train_command_trains_a_global_refiner_for_given_estimator_weights(tmp_path, capsys):
    """``cellpose6d train --refiner-for W --refiner-head global``: the estimator weights are
    used as given (same fingerprint), only the refiner is trained; its manifest names the
    head, and installing it beside other estimator weights is refused."""
    import json

    from cellpose6d.cli import main
    from cellpose6d.train.refiner import install_refiner
    from cellpose6d.weights import fingerprint

    common = ["train", "--estimator", "pixelfusion-depth", "--objects", "toy", "--toy", "8", "--tiny", "--threads", "1",
              "--max-steps", "2", "--batch-size", "4", "--no-progress", "--check-frames", "2"]
    est = tmp_path / "est"
    assert main(common + ["--crop-size", "32", "--num-points", "64", "--epochs", "1", "--no-refiner",
                          "--out", str(est)]) == 0
    assert main(common + ["--refiner-head", "global", "--out", str(tmp_path / "x")]) != 0
    assert "ConfigError: --refiner-head needs --refiner-for" in capsys.readouterr().err
    out = tmp_path / "ref"
    assert main(common + ["--refiner-for", str(est / "pixelfusion-depth.pt"), "--refiner-head", "global",
                          "--refiner-epochs", "1", "--out", str(out)]) == 0
    m = json.loads((out / "manifest.json").read_text())
    assert m["head"] == "global" and m["refiner_weights"] == "pixelfusion-depth-refiner-global.pt"
    assert m["estimator_sha256_16"] == fingerprint(est / "pixelfusion-depth.pt") == fingerprint(out / m["estimator_weights"])
    assert set(m["check"]["results"]) == {"initial", "learned-global"}
    ref = LearnedRefiner(weights=out / m["refiner_weights"], head="global", num_threads=None)
    assert ref.net.head_type == "global" and ref.estimator.key == m["estimator_sha256_16"]
    dest = tmp_path / "weights"
    install_refiner(out, "pixelfusion-depth", "global", dest)
    assert json.loads((dest / "pixelfusion-depth.manifest.json").read_text())["refiner_global"]["head"] == "global"
    assert fingerprint(dest / "pixelfusion-depth.pt") == m["estimator_sha256_16"]
    other = tmp_path / "other"
    other.mkdir()
    (other / "pixelfusion-depth.pt").write_bytes(b"not these weights")
    with pytest.raises(CheckpointError, match="not the estimator"):
        install_refiner(out, "pixelfusion-depth", "global", other)
    assert not (other / "pixelfusion-depth-refiner-global.pt").exists()

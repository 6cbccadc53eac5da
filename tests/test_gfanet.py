"""GFA-Net (``gfanet-rgbd``): RGB-only dense 2D-3D correspondences + weights + weighted PnP.

Shapes, the RGB-only property, hand-worked weighted PnP (exact recovery, planted outliers),
the symmetric coordinate loss, typed errors, and real learning on the toy set."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cellpose6d import registry
from cellpose6d.data.bop import gt_instances
from cellpose6d.errors import ConfigError, InputError
from cellpose6d.estimate.crops import CropConfig
from cellpose6d.estimate.gfanet import (GFANet, GFANetEstimator, PointwiseFeatureAttention, weighted_gauss_newton,
                                        weighted_pnp)
from cellpose6d.geometry.rotations import random_rotations, rotation_about_axis
from cellpose6d.train.loop import ObjectTensors, TrainConfig, _loader, evaluate_estimator, train_estimator
from cellpose6d.estimate.crops import estimator_class
from cellpose6d.train.toy import crop_net_meta, tiny_net_kwargs, toy_datasets, toy_library
from cellpose6d.types import Instance

torch.set_num_threads(1)
TINY = GFANet.tiny_kwargs()
CROP = CropConfig(crop_size=32, num_points=64, min_points=16, depth_window_m=0.08)
K_CROP = np.array([300.0, 300.0, 15.5, 15.5])


def _batch(B=2, N=64, S=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return dict(img=torch.randn(B, 3, S, S, generator=g), points=torch.randn(B, N, 3, generator=g) * 0.02,
                choose=torch.randint(0, S * S, (B, N), generator=g), obj_idx=torch.arange(B) % 2)


def _pose(seed=0):
    R = random_rotations(1, seed)[0]
    return R, np.array([0.01, -0.02, 0.5])


def _project(X, R, t, K=K_CROP):
    P = X @ R.T + t
    return np.stack([K[0] * P[:, 0] / P[:, 2] + K[2], K[1] * P[:, 1] / P[:, 2] + K[3]], -1)


def _rot_err_deg(R1, R2):
    return math.degrees(math.acos(np.clip((np.trace(R1.T @ R2) - 1) / 2, -1, 1)))


# ------------------------------------------------------------------------------ network

def test_output_shapes_ranges_and_nan_pose_fields():
    torch.manual_seed(0)
    net = GFANet(2, 64, 32, **TINY)
    b = _batch(B=3)
    b["obj_idx"] = torch.tensor([0, 1, 1])
    out = net(b["img"], b["points"], b["choose"], b["obj_idx"], return_attention=True)
    assert out["coords"].shape == (3, 64, 3) and out["conf"].shape == (3, 64)
    assert out["emb"].shape == (3, 64, net.emb_dim) and net.emb_dim == TINY["head_width"]
    assert ((out["conf"] > 0) & (out["conf"] < 1)).all()
    # the per-point pose fields exist (contract) but are NaN: the pose is select_poses' PnP
    assert out["R"].shape == (3, 64, 3, 3) and out["trans"].shape == (3, 64, 3)
    assert torch.isnan(out["R"]).all() and torch.isnan(out["trans"]).all()
    # GFAM's pixel-pixel weights at I_1 (stride 4: 8 x 8 = 64 pixels), rows sum to 1
    att = out["attention"]
    assert att.shape == (3, 64, 64) and torch.allclose(att.sum(-1), torch.ones(3, 64), atol=1e-5)
    # per-object output layers: same image, other object -> other coordinates, same features
    with torch.no_grad():
        o0 = net.eval()(b["img"][:1], b["points"][:1], b["choose"][:1], torch.tensor([0]))
        o1 = net(b["img"][:1], b["points"][:1], b["choose"][:1], torch.tensor([1]))
    assert not torch.allclose(o0["coords"], o1["coords"]) and torch.equal(o0["emb"], o1["emb"])


def test_network_is_rgb_only_points_do_not_matter():
    torch.manual_seed(0)
    net = GFANet(2, 64, 32, **TINY).eval()
    b = _batch()
    with torch.no_grad():
        a = net(b["img"], b["points"], b["choose"], b["obj_idx"])
        c = net(b["img"], b["points"] * 7 + 1, b["choose"], b["obj_idx"])
        d = net(b["img"] + 0.5, b["points"], b["choose"], b["obj_idx"])
    for k in ("coords", "conf", "emb"):
        assert torch.equal(a[k], c[k]), k
    assert not torch.allclose(a["coords"], d["coords"])   # ... but the image does


def test_pfa_is_input_times_two_directional_attentions():
    torch.manual_seed(0)
    pfa = PointwiseFeatureAttention(16, 4).eval()
    x = torch.randn(2, 16, 6, 9)
    with torch.no_grad():
        f_h, f_w = pfa.attention(x)
        y = pfa(x)
    assert f_h.shape == (2, 16, 6, 1) and f_w.shape == (2, 16, 1, 9)
    assert torch.allclose(y, x * f_h * f_w) and ((f_h > 0) & (f_h < 1)).all()
    # position-aware: the attention along H changes when one row of the input changes
    x2 = x.clone()
    x2[:, :, 2] += 3.0
    with torch.no_grad():
        f_h2, _ = pfa.attention(x2)
    assert not torch.allclose(f_h2[:, :, 2], f_h[:, :, 2])


def test_gradients_reach_every_parameter():
    torch.manual_seed(0)
    net = GFANet(2, 64, 32, **TINY)
    b = _batch(B=4)
    R = torch.as_tensor(random_rotations(4, 1), dtype=torch.float32)
    b.update(R_gt=R, t_gt=torch.zeros(4, 3), obj_idx=torch.tensor([0, 1, 0, 1]))
    objs = ObjectTensors.from_models(list(toy_library()))
    loss, info = net.training_loss(net(b["img"], b["points"], b["choose"], b["obj_idx"]), b, objs, None, 0.015)
    loss.backward()
    bad = [n for n, p in net.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()
           or p.grad.abs().sum() == 0]
    assert not bad, bad
    assert info["dis"].shape == (4, 64) and (info["dis"] > 0).all()
    assert {n.split(".")[0] for n, _ in net.named_parameters()} == {"features", "pfa", "gfam", "head"}


def test_symmetric_parts_use_the_closest_symmetry_variant():
    """Coordinates predicted for the GT pose T_gt S (S a symmetry) cost nothing; without the
    symmetry the same prediction is an error of centimetres."""
    g = torch.Generator().manual_seed(3)
    B, N = 2, 50
    R = torch.as_tensor(random_rotations(B, 2), dtype=torch.float32)
    t = torch.randn(B, 3, generator=g) * 0.01
    x = torch.randn(B, N, 3, generator=g) * 0.02                       # object-frame surface points
    batch = {"R_gt": R, "t_gt": t, "points": torch.einsum("bij,bnj->bni", R, x) + t[:, None]}
    S = torch.eye(4).repeat(B, 3, 1, 1)                                # identity, 180 deg about z, padding
    S[:, 1, :3, :3] = torch.as_tensor(rotation_about_axis([0, 0, 1], math.pi), dtype=torch.float32)
    pred = torch.einsum("ji,bnj->bni", S[0, 1, :3, :3], x)             # S^-1 x: the coordinates under T_gt S
    e, k = GFANet.coordinate_errors(pred, batch, S)
    assert torch.equal(k, torch.tensor([1, 1])) and e.max() < 1e-6
    e_id, k_id = GFANet.coordinate_errors(pred, batch, S[:, :1])
    assert torch.equal(k_id, torch.tensor([0, 0])) and e_id.mean() > 0.01


# ------------------------------------------------------------------------------ weighted PnP

def test_weighted_pnp_recovers_a_known_pose_exactly():
    rng = np.random.default_rng(0)
    X = rng.uniform(-0.03, 0.03, (80, 3))
    R, t = _pose(1)
    uv = _project(X, R, t)
    Re, te, score, why = weighted_pnp(X, uv, np.ones(80), K_CROP)
    assert why == "" and score == pytest.approx(1.0)
    assert _rot_err_deg(Re, R) < 1e-4 and np.linalg.norm(te - t) < 1e-6
    # Gauss-Newton alone from a pose 5 deg / 1 cm off converges to the same pose
    R0 = rotation_about_axis([1, 1, 0], math.radians(5)) @ R
    Rg, tg = weighted_gauss_newton(X, uv, np.ones(80), K_CROP, R0, t + [0.01, 0, 0.01], iters=30)
    assert _rot_err_deg(Rg, R) < 1e-4 and np.linalg.norm(tg - t) < 1e-6


def test_weights_down_weight_planted_outliers():
    """30 % of the pixels biased by 1.5 px (inside the RANSAC threshold, so only the weights
    can discount them) and 10 % gross outliers (RANSAC's job)."""
    rng = np.random.default_rng(1)
    n = 100
    X = rng.uniform(-0.03, 0.03, (n, 3))
    R, t = _pose(2)
    uv = _project(X, R, t)
    biased = np.arange(30)
    uv[biased] += [1.5, -1.0]
    gross = np.arange(30, 40)
    uv[gross] = rng.uniform(0, 32, (10, 2))
    w = np.ones(n)
    Ru, tu, su, _ = weighted_pnp(X, uv, w, K_CROP, ransac_px=2.5)
    w[biased] = 0.01
    Rw, tw, sw, why = weighted_pnp(X, uv, w, K_CROP, ransac_px=2.5)
    err_u = _rot_err_deg(Ru, R) + 1e3 * np.linalg.norm(tu - t)     # deg + mm
    err_w = _rot_err_deg(Rw, R) + 1e3 * np.linalg.norm(tw - t)
    assert why == "" and err_w < 0.05 * err_u and err_w < 0.05, (err_u, err_w)
    assert err_u > 0.5          # the bias is visible without the weights
    assert 0.5 < sw < su <= 0.9   # the score sums inlier weights: gross outliers and low weights lower it


def test_weighted_pnp_does_not_depend_on_earlier_ransac_calls_or_the_thread():
    """RANSAC draws its minimal sets from a generator seeded per call, not from OpenCV's
    thread-local global RNG: the same inputs give bitwise the same pose after other RANSAC
    calls and re-seeds of that RNG in the thread, and on another thread."""
    import threading

    import cv2

    rng = np.random.default_rng(5)
    n = 120
    X = rng.uniform(-0.03, 0.03, (n, 3))
    R, t = _pose(4)
    uv = _project(X, R, t) + rng.normal(0, 0.7, (n, 2))
    uv[:50] = rng.uniform(0, 32, (50, 2))             # 42 % gross outliers: the drawn sets matter
    w = rng.uniform(0.2, 1.0, n)

    def solve():
        Re, te, s, why = weighted_pnp(X, uv, w, K_CROP, ransac_iters=20)
        return np.concatenate([Re.ravel(), te, [s]]), why

    ref, why = solve()
    assert why == "" and np.linalg.norm(ref[9:12] - t) < 0.005
    for seed in (1, 2):
        cv2.setRNGSeed(seed)
        cv2.solvePnPRansac(X[::-1].copy(), uv, np.array([[300.0, 0, 15.5], [0, 300.0, 15.5], [0, 0, 1]]), None,
                           iterationsCount=37)
        cv2.randu(np.zeros(100), 0.0, 1.0)
        assert np.array_equal(solve()[0], ref)
    out = []
    th = threading.Thread(target=lambda: out.append(solve()[0]))
    th.start()
    th.join()
    assert np.array_equal(out[0], ref)


def test_too_few_pixels_give_score_zero_with_reason():
    X = np.random.default_rng(0).uniform(-0.03, 0.03, (40, 3))
    uv = np.tile([[10.0, 12.0], [11.0, 12.0], [12.0, 13.0]], (14, 1))[:40]   # 3 distinct pixels
    R, t, s, why = weighted_pnp(X, uv, np.ones(40), K_CROP)
    assert s == 0.0 and "distinct" in why and np.array_equal(R, np.eye(3))
    R2, t2, s2, why2 = weighted_pnp(X, _project(X, *_pose()), np.zeros(40), K_CROP)  # all weights 0
    assert s2 == 0.0 and "got 0" in why2


def test_select_poses_gives_the_centred_frame_pose():
    """Exact correspondences at integer crop pixels (random depths along their rays) -> the
    camera pose minus the crop centroid; a crop with one distinct pixel -> score 0 + reason."""
    S, N = 32, 64
    rng = np.random.default_rng(4)
    R, t = _pose(5)
    ch = rng.choice(np.arange(8 * S, 24 * S), N, replace=False)
    u, v = (ch % S).astype(float), (ch // S).astype(float)
    z = rng.uniform(0.48, 0.52, N)
    P = np.stack([(u - K_CROP[2]) * z / K_CROP[0], (v - K_CROP[3]) * z / K_CROP[1], z], -1)
    X = (P - t) @ R                                                     # R^T (P - t)
    centroid = P.mean(0)
    net = GFANet(1, N, S, **TINY)
    out = {"coords": torch.tensor(np.stack([X, X]), dtype=torch.float32), "conf": torch.full((2, N), 0.8)}
    batch = {"choose": torch.tensor(np.stack([ch, np.full(N, ch[0])])), "K_crop": torch.tensor(np.stack([K_CROP] * 2)),
             "centroid": torch.tensor(np.stack([centroid] * 2))}
    Rp, tp, sc = net.select_poses(out, batch)
    assert _rot_err_deg(Rp[0].double().numpy(), R) < 1e-3
    assert np.linalg.norm(tp[0].double().numpy() - (t - centroid)) < 1e-5
    assert float(sc[0]) == pytest.approx(0.8, abs=1e-6)
    assert float(sc[1]) == 0.0 and torch.equal(Rp[1], torch.eye(3)) and torch.equal(tp[1], torch.zeros(3))
    assert out["pose_notes"][0] == "" and "distinct" in out["pose_notes"][1]


# ------------------------------------------------------------------------------ typed errors, registry

def test_bad_input_raises_typed_errors():
    net = GFANet(2, 64, 32, **TINY)
    b = _batch()
    args = [b["img"], b["points"], b["choose"], b["obj_idx"]]
    with pytest.raises(InputError, match="img"):
        net(torch.randn(2, 3, 40, 40), *args[1:])
    with pytest.raises(InputError, match="choose"):
        net(args[0], args[1], args[2] + 32 * 32, args[3])
    with pytest.raises(InputError, match="choose"):
        net(args[0], args[1], args[2][:, :10], args[3])
    with pytest.raises(InputError, match="obj_idx"):
        net(*args[:3], torch.tensor([0, 2]))
    with pytest.raises(InputError, match="crop_size"):
        GFANet(1, 64, 16)
    out = net.eval()(*args)
    with pytest.raises(InputError, match="K_crop"):
        net.select_poses(out, {"choose": b["choose"], "centroid": torch.zeros(2, 3)})
    with pytest.raises(InputError, match="K_crop"):
        net.select_poses(out, {"choose": b["choose"], "centroid": torch.zeros(2, 3), "K_crop": torch.ones(2, 3)})
    with pytest.raises(InputError, match="weighted_pnp"):
        weighted_pnp(np.zeros((10, 3)), np.zeros((9, 2)), np.ones(10), K_CROP)
    with pytest.raises(ConfigError, match="RGB-only"):
        GFANetEstimator.depth(weights="unused.pt")


def test_registry_and_training_hooks():
    assert registry.resolve("estimator", "gfanet-rgbd") == GFANetEstimator.rgbd
    cls, modality = estimator_class("gfanet-rgbd")
    assert cls is GFANetEstimator and modality == "rgbd"
    assert tiny_net_kwargs("gfanet-rgbd") == TINY


# ------------------------------------------------------------------------------ learning

def _meta(lib, kw):
    return crop_net_meta(GFANet, "gfanet", "rgbd", lib, kw, CROP)


def _heldout(net, ds, objs):
    """Mean L1 coordinate error (m) and mean PnP translation error (m) on a dataset."""
    net.eval()
    ce = []
    with torch.no_grad():
        for b in _loader(ds, 32, None):
            out = net(b["img"], b["points"], b["choose"], b["obj_idx"])
            e, _ = net.coordinate_errors(out["coords"], b, objs.sym_T[b["obj_idx"]])
            ce.append(e.mean(1))
    ev = evaluate_estimator(net, ds, objs, ["a", "b"])
    return float(torch.cat(ce).mean()), ev["mean_te_m"], ev["mean_add_m"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    ts = toy_datasets(CROP, "rgbd")
    lib, samples, train_ds, val_ds, objs = ts.library, ts.samples, ts.train_ds, ts.val_ds, ts.objs
    kw = {"num_objects": 2, "num_points": CROP.num_points, "crop_size": CROP.crop_size, **TINY}
    torch.manual_seed(0)
    net = GFANet(**kw)
    before = _heldout(net, val_ds, objs)
    out = tmp_path_factory.mktemp("gfa")
    cfg = TrainConfig(epochs=30, batch_size=8, lr=5e-3, progress=False)
    # no validation set in training: the best epoch is chosen on the training proxy, so the
    # held-out figures below are not selected on
    meta = train_estimator(net, _meta(lib, kw), train_ds, None, objs, cfg, out / "gfanet-rgbd.pt", log=lambda m: None)
    est = GFANetEstimator.rgbd(weights=out / "gfanet-rgbd.pt", num_threads=None)
    return dict(lib=lib, samples=samples, val_ds=val_ds, objs=objs, before=before, meta=meta, est=est,
                untrained=GFANetEstimator.rgbd(net=GFANet(**kw), meta=_meta(lib, kw), num_threads=None), n_val=ts.n_val)


def test_loss_falls_and_heldout_coordinate_and_pose_errors_shrink(trained):
    hist = trained["meta"]["history"]
    assert min(h["loss"] for h in hist[-3:]) < 0.8 * hist[0]["loss"], [h["loss"] for h in hist]
    assert trained["n_val"] >= 10
    c0, te0, add0 = trained["before"]
    c1, te1, add1 = _heldout(trained["est"].net, trained["val_ds"], trained["objs"])
    # 30 short epochs on ~56 RGB crops under random rotations: the coordinates only begin to
    # be learned, but the held-out coordinate error and the PnP pose error both shrink.
    assert c1 < 0.95 * c0, (c0, c1)
    assert te1 < 0.8 * te0 and add1 < 0.8 * add0, (te0, te1, add0, add1)


def test_estimate_api_on_heldout_frames(trained):
    lib, est, raw = trained["lib"], trained["est"], trained["untrained"]
    assert est.name == "gfanet-rgbd" and est.needs_rgb
    te, te_raw = [], []
    for s in trained["samples"][-8:]:
        insts, _ = gt_instances(s, lib)
        hyps = est.estimate(s.frame, insts, lib)
        assert [h.instance_id for h in hyps] == list(range(len(s.gt)))
        for h, h0, g in zip(hyps, raw.estimate(s.frame, insts, lib), s.gt):
            R = h.T_cam_obj[:3, :3]
            assert np.allclose(R @ R.T, np.eye(3), atol=1e-5) and np.linalg.det(R) > 0
            assert 0 < h.score <= 1 and h.notes == []
            te.append(np.linalg.norm(h.T_cam_obj[:3, 3] - g.T_cam_obj[:3, 3]))
            te_raw.append(np.linalg.norm(h0.T_cam_obj[:3, 3] - g.T_cam_obj[:3, 3]))
    assert np.mean(te) < 0.8 * np.mean(te_raw), (np.mean(te), np.mean(te_raw))


def test_failed_pnp_is_a_score_zero_hypothesis_with_reason(trained):
    """All predicted weights 0 -> nothing to solve: score 0, centroid pose, the reason in notes."""
    lib = trained["lib"]
    kw = {"num_objects": 2, "num_points": CROP.num_points, "crop_size": CROP.crop_size, **TINY}
    net = GFANet(**kw)
    with torch.no_grad():
        net.head.out.weight[..., 3] = 0.0
        net.head.out.bias[:, 3] = -1e4        # sigmoid -> exactly 0
    est = GFANetEstimator.rgbd(net=net, meta=_meta(lib, kw), num_threads=None)
    s = trained["samples"][0]
    h = est.estimate(s.frame, [Instance(s.gt[0].mask_visib, [lib[s.gt[0].obj_id].name], instance_id=0)], lib)[0]
    assert h.score == 0.0 and np.array_equal(h.T_cam_obj[:3, :3], np.eye(3))
    assert len(h.notes) == 1 and "PnP needs" in h.notes[0] and h.notes[0].startswith("gfanet-rgbd")


# ------------------------------------------------------------------------------ input channels, coordinate boxes

def test_mask_and_coordconv_channels():
    """The trunk reads RGB + the instance mask rasterised from ``choose`` (closed by 5 x 5) +
    x / y crop coordinates; the ablation without them reads RGB only."""
    net = GFANet(2, 64, 32, **TINY)
    b = _batch(B=1)
    choose = torch.tensor([[5 * 32 + 7, 20 * 32 + 30]])
    x = net.network_input(b["img"], choose)
    assert x.shape == (1, 6, 32, 32) and torch.equal(x[:, :3], b["img"])
    m = x[0, 3]
    assert m[5, 7] == 1 and m[3:8, 5:10].min() == 1 and m[20, 30] == 1 and m[22, 31] == 1
    assert m.sum() == 25 + 5 * 4 and m[5, 10] == 0 and m[12, 12] == 0
    assert torch.allclose(x[0, 4, 0], (torch.arange(32) + 0.5) / 16 - 1) and torch.equal(x[0, 4, :, 3], x[0, 4, 9, 3].expand(32))
    assert torch.allclose(x[0, 5, :, 0], (torch.arange(32) + 0.5) / 16 - 1)
    plain = GFANet(2, 64, 32, mask_input=False, coord_input=False, **TINY)
    assert plain.network_input(b["img"], choose) is b["img"]
    b2 = _batch(B=2)
    assert plain.eval()(b2["img"], b2["points"], b2["choose"], b2["obj_idx"])["coords"].shape == (2, 64, 3)


def test_coordinate_boxes_scale_the_outputs_per_object():
    boxes = [[[-0.01, -0.02, -0.03], [0.01, 0.02, 0.05]], [[-0.1, -0.1, 0.0], [0.1, 0.1, 0.02]]]
    net = GFANet(2, 64, 32, coord_boxes=boxes, **TINY).eval()
    with torch.no_grad():
        net.head.out.weight.zero_()
        net.head.out.bias.zero_()
        net.head.out.bias[:, 0] = 1.0            # x output +1: the box's max x
    b = _batch(B=2)
    out = net(b["img"], b["points"], b["choose"], torch.tensor([0, 1]))
    assert torch.allclose(out["coords"][0], torch.tensor([0.01, 0.0, 0.01]).expand(64, 3), atol=1e-6)
    assert torch.allclose(out["coords"][1], torch.tensor([0.1, 0.0, 0.01]).expand(64, 3), atol=1e-6)
    with pytest.raises(InputError, match="coord_boxes"):
        GFANet(2, 64, 32, coord_boxes=boxes[:1], **TINY)


def test_checkpoint_of_the_rgb_only_input_is_refused(tmp_path):
    """Weights of the network without the mask / CoordConv channels and coordinate boxes (the
    earlier layout) do not fit: a CheckpointError, never silently wrong inputs."""
    from cellpose6d.errors import CheckpointError
    from cellpose6d.weights import save_checkpoint

    lib = toy_library()
    kw = {"num_objects": len(lib), "num_points": CROP.num_points, "crop_size": CROP.crop_size, **TINY}
    old = GFANet(**kw, mask_input=False, coord_input=False).state_dict()
    old = {k: v for k, v in old.items() if not k.startswith("coord_")}
    save_checkpoint(tmp_path / "old.pt", old, _meta(lib, kw))
    with pytest.raises(CheckpointError, match="do not fit"):
        GFANetEstimator.rgbd(weights=tmp_path / "old.pt", num_threads=None)

"""GFA-Net's dense coordinate-map head (``dense_head``): its outputs at the sampled pixels
equal the sampled head's for the same weights, its targets line up with the sampled
points', its loss falls on a few crops, its setting survives the checkpoint, and the
top-k PnP uses only the highest-weight correspondences."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from cellpose6d.errors import InputError
from cellpose6d.estimate.crops import CropConfig
from cellpose6d.estimate.gfanet import CoordinateWeightHead, DenseCoordinateHead, GFANet, GFANetEstimator, weighted_pnp
from cellpose6d.nn.crop_net import parse_net_settings
from cellpose6d.geometry.rotations import random_rotations
from cellpose6d.train.data import AugmentConfig, CropDataset
from cellpose6d.train.toy import crop_net_meta, toy_datasets, toy_library
from cellpose6d.weights import save_checkpoint

torch.set_num_threads(1)
TINY = GFANet.tiny_kwargs()
CROP = CropConfig(crop_size=32, num_points=64, min_points=16, depth_window_m=0.08)


def _batch(B=2, N=64, S=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return dict(img=torch.randn(B, 3, S, S, generator=g), points=torch.zeros(B, N, 3),
                choose=torch.randint(0, S * S, (B, N), generator=g), obj_idx=torch.arange(B) % 2)


def _batches(ds, n, size=8):
    out = []
    for i in range(n):
        items = [ds[j] for j in range(i * size, (i + 1) * size)]
        out.append({k: torch.stack([it[k] for it in items]) for k in items[0]})
    return out


@pytest.fixture(scope="module")
def toy():
    return toy_datasets(CROP, "rgbd", n_frames=12)


def test_dense_head_equals_the_sampled_head_at_the_sampled_pixels_and_maps_only_in_training():
    torch.manual_seed(0)
    old = GFANet(2, 64, 32, **TINY)
    new = GFANet(2, 64, 32, dense_head=True, **TINY)
    assert isinstance(old.head, CoordinateWeightHead) and not isinstance(old.head, DenseCoordinateHead)
    res = new.load_state_dict(old.state_dict(), strict=False)   # a sampled head's weights warm-start it
    assert sorted(res.missing_keys) == ["head.mask_out.bias", "head.mask_out.weight"] and not res.unexpected_keys
    b = _batch()
    old.eval(), new.eval()
    with torch.no_grad():
        new.head.mask_out.bias.fill_(3.0)
        new.head.mask_out.weight.zero_()
        a = old(b["img"], b["points"], b["choose"], b["obj_idx"])
        d = new(b["img"], b["points"], b["choose"], b["obj_idx"])
    assert torch.allclose(a["coords"], d["coords"], atol=1e-6) and torch.allclose(a["emb"], d["emb"], atol=1e-5)
    # the PnP weight is the weight times the visible-mask probability
    assert torch.allclose(d["conf"], a["conf"] * torch.sigmoid(torch.tensor(3.0)), atol=1e-6)
    assert "coord_map" not in d
    new.train()
    t = new(b["img"], b["points"], b["choose"], b["obj_idx"])
    assert t["coord_map"].shape == (2, 3, 32, 32) and t["mask_logit_map"].shape == (2, 32, 32)
    assert t["conf_logit_map"].shape == (2, 32, 32)
    # the map at the choose pixels is the sampled output
    flat = t["coord_map"].flatten(2).transpose(1, 2)
    assert torch.allclose(flat.gather(1, b["choose"].unsqueeze(-1).expand(-1, -1, 3)), t["coords"], atol=1e-6)
    # inference evaluates the head at the choose pixels only: the same values as the maps there
    new.eval()
    with torch.no_grad():
        stem, feats = new.features(new.network_input(b["img"], b["choose"]))
        f_out = new.gfam([p(f) for p, f in zip(new.pfa, feats)])
        pt = new.head(f_out, stem, b["choose"], 32, b["obj_idx"])
        mp = new.head(f_out, stem, b["choose"], 32, b["obj_idx"], maps=True)
    assert pt[4] is None and mp[4][0].shape == (2, 3, 32, 32)
    for i in range(4):
        assert torch.allclose(pt[i], mp[i], atol=1e-5), i


def test_dense_targets_line_up_with_the_sampled_points(toy):
    """The coordinate targets back-projected from the crop's depth map at the choose pixels
    are the sampled points' object coordinates (same pixels, up to the nearest-neighbour
    resampling of the crop), so the two losses train towards the same map."""
    ds = CropDataset(toy.val_ds.patches, CROP, "rgbd", None, dense_targets=True)
    b = _batches(ds, 1, min(8, len(ds)))[0]
    assert b["depth_map"].shape == (len(b["img"]), 32, 32) and b["mask_map"].dtype == torch.bool
    objs = toy.objs
    ident = type(objs)(**{**objs.__dict__, "sym_T": torch.eye(4).expand(len(objs.diameters), 1, 4, 4).clone()})
    net = GFANet(len(toy.library), 64, 32, dense_head=True, **TINY).train()
    out = net(b["img"], b["points"], b["choose"], b["obj_idx"])
    out["coord_map"] = torch.zeros_like(out["coord_map"])
    _, info = net.dense_loss(out, b, ident, 0.015)
    gt = torch.einsum("bji,bnj->bni", b["R_gt"], b["points"] - b["t_gt"].unsqueeze(1))
    ref = gt.abs().sum(-1)
    on = b["mask_map"].flatten(1).gather(1, b["choose"])          # choose pixels on the GT mask
    assert on.float().mean() > 0.9
    err = (info["dis"] - ref).abs()[on]
    assert float(err.median()) < 2e-3 and float(ref.mean()) > 0.01, (float(err.median()), float(ref.mean()))
    with pytest.raises(InputError, match="depth_map"):
        net.dense_loss(out, {k: v for k, v in b.items() if k != "depth_map"}, objs, 0.015)


def test_dense_loss_falls_on_a_few_crops(toy):
    ds = CropDataset(toy.train_ds.patches, CROP, "rgbd", AugmentConfig.none(), dense_targets=True)
    batches = _batches(ds, 2, 6)
    torch.manual_seed(0)
    net = GFANet(len(toy.library), 64, 32, dense_head=True, **TINY).train()
    opt = torch.optim.Adam(net.parameters(), lr=5e-3)
    losses, bce = [], []
    for s in range(24):
        b = batches[s % 2]
        out = net(b["img"], b["points"], b["choose"], b["obj_idx"])
        loss, _ = net.training_loss(out, b, toy.objs, None, 0.015)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        bce.append(float(torch.nn.functional.binary_cross_entropy_with_logits(
            out["mask_logit_map"].detach(), b["mask_map"].float())))
    assert np.mean(losses[-4:]) < 0.7 * np.mean(losses[:2]), losses
    assert np.mean(bce[-4:]) < 0.65 * np.mean(bce[:2]), bce


def test_dense_setting_round_trips_through_the_checkpoint(tmp_path):
    lib = toy_library()
    kw = {"num_objects": len(lib), "num_points": 64, "crop_size": 32, **TINY, "dense_head": True, "pnp_points": 32,
          "pnp_refine_passes": 1}
    torch.manual_seed(1)
    net = GFANet(**kw).eval()
    save_checkpoint(tmp_path / "d.pt", net.state_dict(), crop_net_meta(GFANet, "gfanet", "rgbd", lib, kw, CROP))
    est = GFANetEstimator.rgbd(weights=tmp_path / "d.pt", num_threads=None)
    assert isinstance(est.net.head, DenseCoordinateHead)
    assert est.net.pnp["top_k"] == 32 and est.net.pnp["refine_passes"] == 1
    b = _batch()
    with torch.no_grad():
        assert torch.equal(net(**b)["coords"], est.net(**b)["coords"])
    # without the setting (older checkpoints) the sampled head, all correspondences, two passes
    plain = GFANet(**{k: v for k, v in kw.items() if k not in ("dense_head", "pnp_points", "pnp_refine_passes")})
    assert not isinstance(plain.head, DenseCoordinateHead) and plain.pnp["top_k"] == 0
    assert plain.pnp["refine_passes"] == 2
    assert parse_net_settings(GFANet, "dense_head=true,pnp_points=64") == {"dense_head": True, "pnp_points": 64}
    with pytest.raises(InputError, match="pnp_points"):
        GFANet(**{**kw, "pnp_points": 3})


def test_top_k_pnp_uses_only_the_highest_weight_correspondences():
    rng = np.random.default_rng(0)
    K = np.array([300.0, 300.0, 31.5, 31.5])
    R, t = random_rotations(1, 3)[0], np.array([0.01, -0.02, 0.5])
    X = rng.uniform(-0.03, 0.03, (200, 3))
    P = X @ R.T + t
    uv = np.stack([K[0] * P[:, 0] / P[:, 2] + K[2], K[1] * P[:, 1] / P[:, 2] + K[3]], -1)
    w = np.full(200, 0.9)
    bad = np.arange(0, 200, 2)                      # half the pixels far off, with low weight
    uv[bad] += rng.uniform(15, 30, (len(bad), 2))
    w[bad] = 0.1
    R1, t1, s1, why = weighted_pnp(X, uv, w, K, top_k=40, refine_passes=1, ransac_iters=20)
    assert why == "" and np.abs(R1 - R).max() < 1e-6 and np.abs(t1 - t).max() < 1e-7
    assert s1 == pytest.approx(0.9)                  # all 40 used are inliers, each of weight 0.9
    # all 200 with 20 RANSAC iterations: half are outliers, the score counts the 100 inliers of 200
    _, _, s2, _ = weighted_pnp(X, uv, w, K, ransac_iters=200)
    assert s2 == pytest.approx(0.45, abs=0.01)


def test_dense_head_runs_in_the_onnx_backend():
    pytest.importorskip("onnxruntime")  # the optional [onnx] extra
    pytest.importorskip("onnx")
    from cellpose6d.nn.onnx_backend import OnnxCropNet

    torch.manual_seed(0)
    kw = dict(num_objects=2, num_points=64, crop_size=32, dense_head=True, **TINY)
    net = GFANet(**kw).eval()
    b = _batch()
    with torch.no_grad():
        a = net(**b)
    o = OnnxCropNet(net, "gfanet-rgbd", kw, 1)(b["img"], b["points"], b["choose"], b["obj_idx"])
    for k in ("coords", "conf", "emb"):
        assert torch.allclose(a[k], o[k], atol=1e-5), k

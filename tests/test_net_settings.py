"""Network settings (the papers' ablation switches) from ``cellpose6d train --net``: each switch
removes the modules it names (parameter counts checked against the removed modules' own
counts), changes what the network can see, survives a checkpoint round trip, and a bad key or
value is a ConfigError naming what is accepted."""
from __future__ import annotations

import json

import pytest
import torch

from cellpose6d import registry
from cellpose6d.cli import main
from cellpose6d.errors import ConfigError
from cellpose6d.estimate.cgaf import CGAFNet
from cellpose6d.estimate.crops import CropConfig, estimator_class
from cellpose6d.estimate.dmg6d import DMG6DNet
from cellpose6d.estimate.gfanet import GFANet
from cellpose6d.estimate.pixelfusion import PixelFusionNet
from cellpose6d.nn.crop_net import declared_settings, parse_net_settings
from cellpose6d.train.toy import crop_net_meta, toy_library
from cellpose6d.weights import save_checkpoint

torch.set_num_threads(1)
CROP = CropConfig(crop_size=32, num_points=64, min_points=16, depth_window_m=0.08)


def _n(module) -> int:
    return sum(p.numel() for p in module.parameters())


def _batch(B=2, N=64, S=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(B, 3, S, S, generator=g), torch.randn(B, N, 3, generator=g) * 0.02,
            torch.randint(0, S * S, (B, N), generator=g), torch.arange(B) % 2)


def _dmg(**kw) -> DMG6DNet:
    torch.manual_seed(0)
    kps = [(torch.randn(8, 3) * 0.03).tolist() for _ in range(2)]
    return DMG6DNet(2, 64, 32, keypoints=kps, **DMG6DNet.tiny_kwargs(), **kw).eval()


def test_declared_settings_and_parsing():
    assert declared_settings(DMG6DNet) == {"gff": True, "normal_angle": True}
    assert declared_settings(CGAFNet) == {"graph_attention": True}
    assert declared_settings(GFANet) == {"pfa": True, "gfam": True, "mask_input": True, "coord_input": True,
                                         "dense_head": False, "pnp_points": 0, "pnp_refine_passes": 2}
    assert declared_settings(PixelFusionNet) == {}
    assert parse_net_settings(DMG6DNet, "gff=false, normal_angle=OFF") == {"gff": False, "normal_angle": False}
    assert parse_net_settings(GFANet, "pfa=0,gfam=yes") == {"pfa": False, "gfam": True}
    assert parse_net_settings(DMG6DNet, "") == {}


def test_bad_key_or_value_is_a_config_error_naming_what_is_accepted():
    with pytest.raises(ConfigError, match=r"'gat' is not one of DMG6DNet's.*gff.*normal_angle"):
        parse_net_settings(DMG6DNet, "gat=false")
    with pytest.raises(ConfigError, match="accepts: none"):
        parse_net_settings(PixelFusionNet, "gff=false")
    with pytest.raises(ConfigError, match="expected true or false"):
        parse_net_settings(CGAFNet, "graph_attention=maybe")
    with pytest.raises(ConfigError, match="expected KEY=VALUE"):
        parse_net_settings(GFANet, "pfa")
    # constructor arguments that are no declared setting are not reachable this way
    with pytest.raises(ConfigError, match="not one of"):
        parse_net_settings(DMG6DNet, "vote_iters=5")


def test_dmg6d_without_gff_drops_the_fusion_modules_and_the_point_stream_stops_seeing_the_image():
    full, ablated = _dmg(), _dmg(gff=False)
    assert ablated.fusion is None and len(full.fusion) == 7
    assert _n(full) - _n(ablated) == _n(full.fusion)
    assert ablated.emb_dim == full.emb_dim
    img, pts, choose, oi = _batch()
    img2 = img + torch.randn_like(img)          # another normal-angle image, same points
    with torch.no_grad():
        pd = full.emb_dim - 2 * 16               # the point-stream part of emb (tiny img_dim 16)
        a, b = ablated(img, pts, choose, oi)["emb"], ablated(img2, pts, choose, oi)["emb"]
        assert torch.equal(a[..., -pd:], b[..., -pd:])          # no fusion: points never see the image
        assert not torch.allclose(a[..., 16:32], b[..., 16:32])  # the angle features do
        fa, fb = full(img, pts, choose, oi)["emb"], full(img2, pts, choose, oi)["emb"]
        assert not torch.allclose(fa[..., -pd:], fb[..., -pd:])  # with GFF they do


def test_dmg6d_without_normal_angle_ignores_the_angle_image():
    full, ablated = _dmg(), _dmg(normal_angle=False)
    assert all(f.fuse_nv is None for f in ablated.fusion) and all(f.fuse_nv is not None for f in full.fusion)
    assert ablated.emb_dim == full.emb_dim - 16
    # removed: the 7 fuse_nv blocks, the angle input channels of each fuse_global conv and the
    # heads' inputs of the 16 angle features (3 heads: CBAM channel MLP + spatial, first MLP layer)
    removed_nv = sum(_n(f.fuse_nv) for f in full.fusion)
    removed_glob = sum(f.fuse_global[0].weight.shape[0] * (f.fuse_global[0].weight.shape[1] - g.fuse_global[0].weight.shape[1])
                       for f, g in zip(full.fusion, ablated.fusion))
    removed_heads = sum(_n(h) for h in (full.kp_head, full.ctr_head, full.seg_head)) - \
        sum(_n(h) for h in (ablated.kp_head, ablated.ctr_head, ablated.seg_head))
    assert removed_heads > 0
    assert _n(full) - _n(ablated) == removed_nv + removed_glob + removed_heads
    img, pts, choose, oi = _batch()
    with torch.no_grad():
        a = ablated(img, pts, choose, oi)
        b = ablated(torch.zeros_like(img), pts, choose, oi)
        assert torch.equal(a["kp_offsets"], b["kp_offsets"]) and torch.equal(a["R"], b["R"])
        fa, fb = full(img, pts, choose, oi), full(torch.zeros_like(img), pts, choose, oi)
        assert not torch.allclose(fa["kp_offsets"], fb["kp_offsets"])


def test_cgaf_without_graph_attention():
    kw = dict(CGAFNet.tiny_kwargs())
    torch.manual_seed(0)
    full, ablated = CGAFNet(2, 64, 32, **kw), CGAFNet(2, 64, 32, **kw, graph_attention=False)
    assert ablated.fusion is None
    node = kw["color_dim"] + full.geometry.out_channels
    assert full.emb_dim == node + full.fusion.out_channels + kw["global_dim"]
    assert ablated.emb_dim == node + kw["global_dim"]
    # the global feature's first layer now reads the node features instead of the GAT output
    glob_diff = kw["global_dim"] * (full.fusion.out_channels - node)
    head_diff = _n(full.heads) - _n(ablated.heads)
    assert head_diff > 0
    assert _n(full) - _n(ablated) == _n(full.fusion) + glob_diff + head_diff
    out = ablated.eval()(*_batch())
    assert out["emb"].shape[-1] == ablated.emb_dim and torch.isfinite(out["trans"]).all()


def test_gfanet_without_pfa_and_without_gfam():
    kw = dict(GFANet.tiny_kwargs())
    torch.manual_seed(0)
    full, no_pfa, no_gfam = GFANet(2, 64, 32, **kw), GFANet(2, 64, 32, **kw, pfa=False), GFANet(2, 64, 32, **kw, gfam=False)
    assert no_pfa.pfa is None and _n(full) - _n(no_pfa) == _n(full.pfa)
    g = full.gfam
    attention = sum(_n(m) for m in (g.theta, g.phi, g.se, g.lam, g.tau))
    assert not hasattr(no_gfam.gfam, "theta") and _n(full) - _n(no_gfam) == attention
    img, pts, choose, oi = _batch()
    with torch.no_grad():
        out = no_gfam.eval()(img, pts, choose, oi, return_attention=True)
    assert "attention" not in out and torch.isfinite(out["coords"]).all()


@pytest.mark.parametrize("name,cls,arch,modality,setting,extra", [
    ("cgaf-depth", CGAFNet, "cgaf", "depth", {"graph_attention": False}, {"fuse": False}),   # unfolded BatchNorm
    ("gfanet-rgbd", GFANet, "gfanet", "rgbd", {"pfa": False, "gfam": False}, {}),
])
def test_checkpoint_with_a_switch_loads_back_into_the_same_architecture(tmp_path, name, cls, arch, modality, setting,
                                                                        extra):
    lib = toy_library()
    kw = {"num_objects": 2, "num_points": 64, "crop_size": 32, "in_channels": 3, **cls.tiny_kwargs(), **setting}
    net = cls(**kw)
    path = save_checkpoint(tmp_path / f"{name}.pt", net.state_dict(), crop_net_meta(cls, arch, modality, lib, kw, CROP))
    est = registry.create("estimator", name, weights=path, num_threads=None, **extra)
    assert _n(est.net) == _n(net) and est.net.emb_dim == net.emb_dim
    for k, v in setting.items():
        assert est.meta["net_kwargs"][k] is v


def test_train_cli_net_switch_reaches_checkpoint_manifest_and_estimator(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["train", "--estimator", "dmg6d-depth", "--objects", "toy", "--toy", "4", "--check-frames", "0", "--tiny",
            "--crop-size", "32", "--num-points", "64", "--max-steps", "1", "--batch-size", "4", "--threads", "1",
            "--no-progress", "--epochs", "1", "--no-refiner", "--out", str(out), "--net", "normal_angle=false"]
    assert main(args) == 0
    m = json.loads((out / "manifest.json").read_text())
    assert m["net_settings"] == {"gff": True, "normal_angle": False}
    est = registry.create("estimator", "dmg6d-depth", weights=out / "dmg6d-depth.pt", num_threads=None)
    assert est.net.normal_angle is False and est.net.gff is True
    assert all(f.fuse_nv is None for f in est.net.fusion)
    # a bad key stops the command before any work, naming the accepted keys
    assert main(args[:-1] + ["graph_attention=false"]) == 2
    err = capsys.readouterr().err
    assert "graph_attention" in err and "gff" in err and "normal_angle" in err
    assert estimator_class("dmg6d-depth")[0].network_cls is DMG6DNet

"""The pixel-wise fusion network's building blocks and the crop-network contract of PixelFusionNet."""
from __future__ import annotations

import pytest
import torch

from cellpose6d.errors import InputError
from cellpose6d.estimate.pixelfusion import PixelFusionNet
from cellpose6d.nn.pointnet import PointNetGeometry, farthest_point_sample, propagate
from cellpose6d.nn.psp import PSPNet
from cellpose6d.nn.resnet import ResNet18Trunk
from cellpose6d.train.toy import tiny_pixelfusion_kwargs

torch.set_num_threads(1)


def _inputs(B=3, N=64, S=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(B, 3, S, S, generator=g), torch.randn(B, N, 3, generator=g) * 0.03,
            torch.randint(0, S * S, (B, N), generator=g), torch.tensor([0, 1, 0][:B]))


def test_resnet_trunk_output_strides():
    x = torch.randn(2, 3, 64, 64)
    assert ResNet18Trunk(widths=(8, 16, 16, 24))(x).shape == (2, 24, 8, 8)       # dilated: stride 8
    t = ResNet18Trunk(widths=(8, 16, 16, 24), dilate_last=False)
    assert t.output_stride == 16 and t(x).shape == (2, 24, 4, 4)


@pytest.mark.parametrize("S", [32, 64, 80])
def test_psp_upsamples_to_crop_size(S):
    f = PSPNet(S, trunk_widths=(8, 8, 16, 16), bottleneck=16, up_widths=(16, 8), out_channels=12)
    assert f(torch.randn(2, 3, S, S)).shape == (2, 12, S, S)


def test_fps_spreads_and_is_deterministic():
    g = torch.Generator().manual_seed(1)
    # A dense cluster plus 4 far outliers: FPS must pick the outliers among the first 5 centres.
    cluster = torch.randn(1, 200, 3, generator=g) * 0.001
    far = torch.tensor([[[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0]]])
    pts = torch.cat([cluster, far], 1)
    idx = farthest_point_sample(pts, 5)
    assert set(range(200, 204)) <= set(idx[0].tolist())
    assert torch.equal(idx, farthest_point_sample(pts, 5))


def test_propagate_is_exact_at_centres():
    xyz = torch.rand(2, 30, 3)
    feats = torch.randn(2, 5, 30)
    out = propagate(xyz, xyz, feats)   # every point is a centre: interpolation returns its own feature
    assert torch.allclose(out, feats, atol=1e-4)


def test_pointnet_geometry_shapes():
    geo = PointNetGeometry((16, 32), (16, 4), (8, 4), (24, 24))
    f1, f2 = geo(torch.randn(2, 64, 3) * 0.03)
    assert f1.shape == (2, 16, 64) and f2.shape == (2, 32 + 48, 64)


def test_pixelfusion_contract_outputs():
    net = PixelFusionNet(2, 64, 32, **tiny_pixelfusion_kwargs()).eval()
    img, pts, choose, oi = _inputs()
    out = net(img, pts, choose, oi)
    B, N = pts.shape[:2]
    assert out["rot"].shape == (B, N, 4) and out["trans"].shape == (B, N, 3)
    assert out["conf"].shape == (B, N) and out["emb"].shape == (B, N, net.emb_dim)
    assert torch.allclose(out["rot"].norm(dim=-1), torch.ones(B, N), atol=1e-5)
    assert bool(((out["conf"] > 0) & (out["conf"] < 1)).all())


def test_pixelfusion_per_object_heads_differ_and_batch_independent():
    net = PixelFusionNet(2, 64, 32, **tiny_pixelfusion_kwargs()).eval()
    img, pts, choose, _ = _inputs(B=2)
    with torch.no_grad():
        a = net(img, pts, choose, torch.tensor([0, 0]))
        b = net(img, pts, choose, torch.tensor([1, 1]))
        single = net(img[:1], pts[:1], choose[:1], torch.tensor([0]))
    assert not torch.allclose(a["rot"], b["rot"])                 # obj_idx selects another head
    assert torch.allclose(a["emb"], b["emb"])                     # ... on the same fused feature
    assert torch.allclose(single["trans"][0], a["trans"][0], atol=1e-5)   # eval: no cross-batch coupling


def test_pixelfusion_uses_image_and_points():
    net = PixelFusionNet(1, 64, 32, **tiny_pixelfusion_kwargs()).eval()
    img, pts, choose, _ = _inputs(B=1)
    oi = torch.tensor([0])
    with torch.no_grad():
        base = net(img, pts, choose, oi)["emb"]
        other_img = net(img.flip(-1), pts, choose, oi)["emb"]
        other_pts = net(img, pts * 1.5, choose, oi)["emb"]
    assert (base - other_img).abs().max() > 1e-3 and (base - other_pts).abs().max() > 1e-3


def test_pixelfusion_gradients_reach_both_branches():
    net = PixelFusionNet(2, 64, 32, **tiny_pixelfusion_kwargs())
    img, pts, choose, oi = _inputs()
    out = net(img, pts, choose, oi)
    (out["trans"].sum() + out["conf"].sum() + out["rot"][..., 1:].sum()).backward()
    assert net.cnn.trunk.stem[0].weight.grad.abs().sum() > 0
    assert net.geometry.conv1[0].weight.grad.abs().sum() > 0


def test_pixelfusion_rejects_bad_inputs():
    net = PixelFusionNet(2, 64, 32, **tiny_pixelfusion_kwargs())
    img, pts, choose, oi = _inputs()
    with pytest.raises(InputError, match="obj_idx"):
        net(img, pts, choose, torch.tensor([0, 1, 2]))
    with pytest.raises(InputError, match="img"):
        net(img[:, :, :16], pts, choose, oi)
    with pytest.raises(InputError, match="choose"):
        net(img, pts, choose[:, :10], oi)


def test_default_sizes_fit_the_budget():
    """Defaults: a few 100 k parameters (weights file well under 20 MB)."""
    net = PixelFusionNet(8, 256, 64)
    n = sum(p.numel() for p in net.parameters())
    assert 1e5 < n < 2e6   # float32: < 8 MB


def test_fused_inference_copy_matches():
    net = PixelFusionNet(2, 64, 32, **tiny_pixelfusion_kwargs()).eval()
    img, pts, choose, oi = _inputs()
    with torch.no_grad():
        # non-trivial BatchNorm statistics, so folding has something to fold
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 2.0)
        a = net(img, pts, choose, oi)
        b = net.fused_for_inference()(img, pts, choose, oi)
    for k in ("rot", "trans", "conf", "emb"):
        assert torch.allclose(a[k], b[k], atol=1e-4), k

"""DMG6D's inference shortcuts against their plain definitions: the pixel-to-point k-NN on
the integer lattice, the prefix-sum window sums of the hole fill, the shared distance
matrices of the point layers, and the BatchNorm-folded channels-last copy."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from cellpose6d.estimate.dmg6d import DMG6DNet, PointUp, box_sum, depth_image_from_points, pixel_knn
from cellpose6d.nn.pointnet import index_points

torch.set_num_threads(1)


def _grids64(choose: torch.Tensor, S: int, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    """point_grid / map_grid in float64: points (B, n, 2), map pixels (h * w, 2)."""
    u, v = (choose % S).double(), (choose // S).double()
    pts = torch.stack([(2 * u + 1) / S - 1, (2 * v + 1) / S - 1], dim=-1)
    ys, xs = torch.meshgrid((2 * torch.arange(h).double() + 1) / h - 1, (2 * torch.arange(w).double() + 1) / w - 1,
                            indexing="ij")
    return pts, torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=-1)


def _reference_knn(choose: torch.Tensor, S: int, h: int, w: int, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(indices, distances) of the k nearest points by sorting float64 distances (stable)."""
    g, pix = _grids64(choose, S, h, w)
    d = torch.cdist(pix.unsqueeze(0).expand(g.shape[0], -1, -1), g, compute_mode="donot_use_mm_for_euclid_dist")
    order = torch.sort(d, dim=-1, stable=True).indices[..., :k]
    return order, d.gather(-1, order)


@pytest.mark.parametrize("S,h,w,n", [(64, 32, 32, 128), (64, 4, 4, 16), (32, 16, 16, 40), (48, 12, 6, 50)])
def test_pixel_knn_equals_sorted_distances(S, h, w, n):
    g = torch.Generator().manual_seed(S + h + n)
    choose = torch.randint(0, S * S, (3, n), generator=g)
    choose[0, 1] = choose[0, 0]              # a repeated pixel: two points at the same distance
    idx = pixel_knn(choose, S, h, w, 4)
    ref, dref = _reference_knn(choose, S, h, w, 4)
    assert idx.shape == (3, h * w, 4) and idx.dtype == torch.int64
    assert len({tuple(r) for r in idx.reshape(-1, 4).tolist()}) > 1
    g64, pix = _grids64(choose, S, h, w)
    d = (index_points(g64, idx) - pix[None, :, None]).norm(dim=-1)
    torch.testing.assert_close(d, dref, rtol=0, atol=1e-12)          # the k nearest, nearest first
    assert bool((idx.diff(dim=-1) != 0).all())                       # k distinct points
    if S == 64 and h == w:                                            # exact coordinates: ties to the lower index
        assert torch.equal(idx, ref)


def test_pixel_knn_chunks_and_small_k():
    choose = torch.randint(0, 64 * 64, (9, 128), generator=torch.Generator().manual_seed(1))   # 2 chunks
    whole = torch.cat([pixel_knn(choose[i:i + 1], 64, 32, 32, 4) for i in range(9)])
    assert torch.equal(pixel_knn(choose, 64, 32, 32, 4), whole)
    assert torch.equal(pixel_knn(choose, 64, 32, 32, 1), whole[..., :1])
    assert pixel_knn(choose[:, :3], 64, 8, 8, 5).shape == (9, 64, 3)      # k capped at the points


def test_box_sum_equals_window_sum():
    x = torch.rand(2, 2, 21, 17, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    for k in (1, 3, 9, 15):
        ref = F.avg_pool2d(x, k, stride=1, padding=k // 2, count_include_pad=True) * k * k
        torch.testing.assert_close(box_sum(x, k), ref, rtol=1e-12, atol=1e-12)
    full = box_sum(x, 45)                                             # wider than the image: the whole sum
    torch.testing.assert_close(full, x.sum((-2, -1), keepdim=True).expand_as(x), rtol=1e-12, atol=1e-12)


def test_depth_image_equals_pooled_fill():
    """The prefix-sum fill against the windowed means it stands for (avg_pool2d, count_include_pad=False)."""
    g = torch.Generator().manual_seed(3)
    S, N = 32, 60
    pts = torch.randn(2, N, 3, generator=g) * 0.02
    # points in the top-left 8 x 8 pixels: the far corner stays unfilled
    choose = torch.randint(0, 8, (2, N), generator=g) * S + torch.randint(0, 8, (2, N), generator=g)
    fills = (3, 5, 9, 17)
    img = depth_image_from_points(pts, choose, S, 10.0, fills)
    z = pts[..., 2] * 10.0
    val = torch.zeros(2, S * S).scatter_add_(1, choose, z)
    cnt = torch.zeros(2, S * S).scatter_add_(1, choose, torch.ones_like(z))
    sampled = (cnt > 0).float()
    val = (val / cnt.clamp_min(1)).view(2, 1, S, S)
    have = sampled.view(2, 1, S, S).clone()
    for k in fills:
        num = F.avg_pool2d(val * have, k, stride=1, padding=k // 2, count_include_pad=False)
        den = F.avg_pool2d(have, k, stride=1, padding=k // 2, count_include_pad=False)
        new = (den > 0) & (have == 0)
        val = torch.where(new, num / den.clamp_min(1e-12), val)
        have = torch.where(new, torch.ones_like(have), have)
    torch.testing.assert_close(img, torch.cat([val * have, have, sampled.view(2, 1, S, S)], 1), rtol=0, atol=1e-5)
    assert 0 < float(img[:, 1].mean()) < 1 and float(img[:, 2].sum()) > 0


def _net_and_batch():
    g = torch.Generator().manual_seed(4)
    kps = [(torch.randn(8, 3, generator=g) * 0.03).tolist() for _ in range(2)]
    torch.manual_seed(0)
    net = DMG6DNet(2, 64, 32, keypoints=kps, **DMG6DNet.tiny_kwargs()).eval()
    for m in net.modules():                  # BatchNorm statistics that are not the identity
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5, generator=g)
            m.running_var.uniform_(0.5, 2.0, generator=g)
            m.weight.data.uniform_(0.5, 1.5, generator=g)
    batch = (torch.randn(3, 3, 32, 32, generator=g), torch.randn(3, 64, 3, generator=g) * 0.02,
             torch.randint(0, 32 * 32, (3, 64), generator=g), torch.tensor([0, 1, 0]))
    return net, batch


def test_prepare_equals_layer_searches():
    net, (img, pts, choose, oi) = _net_and_batch()
    pts = pts.clone()
    pts[:, 2] = pts[:, 0]     # two kept points at the same place: equally near ones, the first wins
    with torch.no_grad():
        p = net.prepare(img, pts, choose, oi)
        xyz, _ = net.point_levels(pts, choose)
        for i, layer in enumerate(net.point_down):
            assert torch.equal(p[f"knn_down{i}"], layer.neighbours(xyz[i]))
        for j, lvl in enumerate((3, 2, 1, 0)):
            assert torch.equal(p[f"knn_up{j}"], PointUp.nearest(xyz[lvl], xyz[lvl + 1]))
        assert torch.equal(p["knn_fuse4"], p["knn_fuse2"]) and torch.equal(p["knn_fuse6"], p["knn_fuse0"])


def test_fused_copy_matches_training_form():
    net, batch = _net_and_batch()
    fused = net.fused_for_inference()
    assert fused.channels_last and not net.channels_last
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fused.modules())
    with torch.no_grad():
        a, b = net(*batch), fused(*batch)
    for k in ("conf", "emb", "keypoints", "R", "trans"):
        torch.testing.assert_close(b[k], a[k], rtol=0, atol=2e-4, msg=k)
    assert float(a["emb"].std()) > 1e-3


def test_sample_map_gather_form_equals_grid_sample(monkeypatch):
    """The gather of 4 neighbours that an ONNX export of sample_map holds, against grid_sample
    (border padding: points outside the map included)."""
    from cellpose6d.estimate.dmg6d import sample_map

    g = torch.Generator().manual_seed(5)
    feat = torch.randn(3, 8, 5, 7, generator=g)
    grid = torch.rand(3, 11, 2, generator=g) * 2.4 - 1.2
    ref = sample_map(feat, grid)
    monkeypatch.setattr(torch.onnx, "is_in_onnx_export", lambda: True)
    out = sample_map(feat, grid)
    assert out.shape == (3, 11, 8)
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-5)
    assert float(ref.std()) > 0.1


def test_pixel_knn_numpy_and_torch_steps_give_the_same_indices():
    """The CPU path (numpy) and the torch path compute the same integer keys: bitwise the same
    neighbours, repeated pixels, non-square maps and chunking included."""
    g = torch.Generator().manual_seed(11)
    for S, h, w, n, B in [(64, 32, 32, 128, 5), (64, 16, 16, 64, 3), (48, 12, 6, 50, 2), (32, 5, 7, 9, 4),
                          (64, 32, 32, 128, 70)]:
        choose = torch.randint(0, S * S, (B, n), generator=g)
        choose[:, 1] = choose[:, 0]
        for k in (1, 4):
            a = pixel_knn(choose, S, h, w, k, use_numpy=True)
            b = pixel_knn(choose, S, h, w, k, use_numpy=False)
            assert a.dtype == b.dtype == torch.int64 and a.shape == (B, h * w, min(k, n))
            assert torch.equal(a, b), (S, h, w, n, B, k)

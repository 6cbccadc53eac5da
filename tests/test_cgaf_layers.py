"""EdgeConv and graph-attention layers of C/G-AF: graph, equivariance, attention."""
import pytest
import torch

from cellpose6d.errors import InputError
from cellpose6d.nn.edgeconv import EdgeConv, EdgeConvGeometry, gather_neighbours, knn_graph
from cellpose6d.nn.gat import GraphAttentionLayer

torch.set_num_threads(1)


def _points(B=2, N=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(B, N, 3, generator=g) * 0.1


def test_knn_graph_matches_brute_force_and_contains_self():
    pts = _points()
    idx = knn_graph(pts, 10)
    assert idx.shape == (2, 64, 10) and idx.dtype == torch.int64
    d = ((pts[:, :, None] - pts[:, None]) ** 2).sum(-1)
    ref = d.argsort(-1)[..., :10]
    assert torch.equal(idx.sort(-1).values, ref.sort(-1).values)
    assert (idx[..., 0] == torch.arange(64)).all()  # nearest is the point itself


def test_knn_graph_rejects_k_larger_than_n():
    with pytest.raises(InputError, match="k="):
        knn_graph(_points(N=5), 10)


def test_gather_neighbours():
    f = torch.arange(2 * 5 * 3, dtype=torch.float32).view(2, 5, 3)
    idx = torch.tensor([[[1, 2]] * 5, [[4, 0]] * 5])
    g = gather_neighbours(f, idx)
    assert g.shape == (2, 5, 2, 3)
    assert torch.equal(g[1, 3, 0], f[1, 4]) and torch.equal(g[0, 2, 1], f[0, 2])


def test_edgeconv_equals_explicit_edge_mlp_max():
    """The max-before-activation shortcut equals max_j act(Theta(p_j - p_i) + Phi p_i)."""
    torch.manual_seed(0)
    layer = EdgeConv(3, 16)
    pts = _points()
    idx = knn_graph(pts, 10)
    nb = gather_neighbours(pts, idx)
    edge = layer.theta(nb - pts[:, :, None]) + layer.phi(pts)[:, :, None]
    ref = layer.act(edge).amax(2)
    assert torch.allclose(layer(pts, idx), ref, atol=1e-6)


def test_edgeconv_geometry_is_permutation_equivariant():
    torch.manual_seed(0)
    net = EdgeConvGeometry(widths=(64, 64, 64), k=10)
    pts = _points()
    out, _ = net(pts)
    perm = torch.randperm(pts.shape[1])
    out_p, _ = net(pts[:, perm])
    assert out.shape == (2, 64, 64)
    assert torch.allclose(out_p, out[:, perm], atol=1e-6)
    # and it is not trivially constant across points
    assert out.std(dim=1).mean() > 1e-4


def test_gat_attention_sums_to_one_and_shapes():
    torch.manual_seed(0)
    gat = GraphAttentionLayer(32, 16, heads=2)
    x = torch.randn(2, 64, 32)
    idx = knn_graph(_points(), 10)
    out, att = gat(x, idx, return_attention=True)
    assert out.shape == (2, 64, 32) and att.shape == (2, 2, 64, 10)
    assert torch.allclose(att.sum(-1), torch.ones(2, 2, 64), atol=1e-5)
    assert (att >= 0).all()
    # heads differ (separate H^k and ga^k) and weights are not uniform
    assert not torch.allclose(att[:, 0], att[:, 1])
    assert att.std() > 1e-3


def test_gat_matches_per_head_reference():
    """Eq. (1)-(2) written out per node and head."""
    torch.manual_seed(1)
    gat = GraphAttentionLayer(8, 4, heads=2)
    x = torch.randn(1, 12, 8)
    idx = knn_graph(_points(B=1, N=12), 4)
    out = gat(x, idx)
    z = gat.H(x).view(1, 12, 2, 4)
    ref = torch.empty(1, 12, 8)
    for i in range(12):
        for h in range(2):
            nb = idx[0, i]
            a = torch.cat([gat.att_i[h], gat.att_j[h]])
            e = torch.stack([gat.leaky(a @ torch.cat([z[0, i, h], z[0, j, h]])) for j in nb])
            w = torch.softmax(e, 0)
            ref[0, i, h * 4:(h + 1) * 4] = (w[:, None] * z[0, nb, h]).sum(0)
    ref = gat.theta(ref + gat.bias)
    assert torch.allclose(out, ref, atol=1e-5)


def test_gat_is_permutation_equivariant():
    torch.manual_seed(0)
    gat = GraphAttentionLayer(16, 8, heads=2)
    pts = _points(B=1, N=40)
    x = torch.randn(1, 40, 16)
    out = gat(x, knn_graph(pts, 10))
    perm = torch.randperm(40)
    out_p = gat(x[:, perm], knn_graph(pts[:, perm], 10))
    assert torch.allclose(out_p, out[:, perm], atol=1e-6)


def test_gat_rejects_wrong_width():
    gat = GraphAttentionLayer(16, 8)
    with pytest.raises(InputError, match="16"):
        gat(torch.randn(1, 10, 15), knn_graph(_points(B=1, N=10), 4))


def test_knn_kdtree_and_cdist_agree():
    pts = _points(B=3, N=200, seed=3)
    a = knn_graph(pts, 10, method="kdtree")
    b = knn_graph(pts, 10, method="cdist")
    assert torch.equal(a.sort(-1).values, b.sort(-1).values)
    with pytest.raises(InputError, match="method"):
        knn_graph(pts, 10, method="ball")

"""C/G-AF network (C/G-AF): crop-network contract, gradients, learning on a toy batch."""
import pytest
import torch

from cellpose6d.errors import InputError
from cellpose6d.estimate.cgaf import CGAFNet, ColorEncoder
from cellpose6d.nn.crop_net import gather_pixels

torch.set_num_threads(1)

def quat_to_rotmat(q):
    """(..., 4) unit quaternions (w, x, y, z) -> (..., 3, 3)."""
    w, x, y, z = q.unbind(-1)
    R = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)
    return R.reshape(*q.shape[:-1], 3, 3)


SMALL = CGAFNet.tiny_kwargs()


def _random_rotations(n, g):
    q = torch.randn(n, 4, generator=g)
    return quat_to_rotmat(q / q.norm(dim=-1, keepdim=True))


def _toy_batch(B=4, N=128, S=32, num_objects=2, seed=0):
    """Per crop: model points of its object seen under a random pose, centred; fixed image."""
    g = torch.Generator().manual_seed(seed)
    models = [torch.randn(300, 3, generator=g) * torch.tensor([0.04, 0.02, 0.01]) for _ in range(num_objects)]
    obj_idx = torch.arange(B) % num_objects
    R = _random_rotations(B, g)
    t = torch.randn(B, 3, generator=g) * 0.02 + torch.tensor([0.0, 0.0, 0.5])
    pts, model_pts = [], []
    for b in range(B):
        m = models[int(obj_idx[b])]
        sel = torch.randperm(m.shape[0], generator=g)[:N]
        pts.append(m[sel] @ R[b].T + t[b])
        model_pts.append(m[:100])
    pts = torch.stack(pts)
    centroid = pts.mean(1)
    img = torch.randn(B, 3, S, S, generator=g)
    choose = torch.randint(0, S * S, (B, N), generator=g)
    return dict(img=img, points=pts - centroid[:, None], choose=choose, obj_idx=obj_idx,
                R=R, t=t - centroid, model=torch.stack(model_pts))


def _add_conf_loss(out, batch, w=0.015):
    """Per-point ADD of the predicted pose with the confidence term (DenseFusion-style)."""
    Rp = quat_to_rotmat(out["rot"])  # (B, N, 3, 3)
    tp = out["trans"]  # (B, N, 3)
    m = batch["model"]  # (B, M, 3)
    pred = torch.einsum("bnij,bmj->bnmi", Rp, m) + tp[:, :, None]
    gt = (m @ batch["R"].transpose(1, 2) + batch["t"][:, None])[:, None]
    dist = (pred - gt).norm(dim=-1).mean(-1)  # (B, N) metres
    c = out["conf"]
    return (dist * c - w * torch.log(c)).mean(), dist


def test_output_contract_shapes_and_ranges():
    torch.manual_seed(0)
    net = CGAFNet(3, 128, 32, **SMALL)
    b = _toy_batch(B=3, num_objects=3)
    out = net(b["img"], b["points"], b["choose"], b["obj_idx"])
    assert set(out) >= {"rot", "trans", "conf", "emb"}
    assert out["rot"].shape == (3, 128, 4) and out["trans"].shape == (3, 128, 3)
    assert out["conf"].shape == (3, 128) and out["emb"].shape == (3, 128, net.emb_dim)
    assert torch.allclose(out["rot"].norm(dim=-1), torch.ones(3, 128), atol=1e-5)
    assert ((out["conf"] > 0) & (out["conf"] < 1)).all()
    assert all(v.dtype == torch.float32 for v in out.values())
    # emb = [pixel-wise (colour 16 + geometry 32) || attentional (2 heads x 16) || global 32]
    assert net.emb_dim == 16 + 32 + 2 * 16 + 32


def test_depth_variant_and_other_point_counts():
    net = CGAFNet(1, 256, 40, in_channels=3, **SMALL).eval()
    g = torch.Generator().manual_seed(1)
    with torch.inference_mode():
        for N in (10, 64, 300):  # any N >= k works, not only the training N
            out = net(torch.randn(2, 3, 40, 40, generator=g), torch.randn(2, N, 3, generator=g) * 0.02,
                      torch.randint(0, 1600, (2, N), generator=g), torch.zeros(2, dtype=torch.int64))
            assert out["rot"].shape == (2, N, 4)


def test_attention_output_sums_to_one():
    net = CGAFNet(2, 64, 32, **SMALL)
    b = _toy_batch(B=2, N=64)
    out = net(b["img"], b["points"], b["choose"], b["obj_idx"], return_attention=True)
    att = out["attention"]
    assert att.shape == (2, 2, 64, 10)
    assert torch.allclose(att.sum(-1), torch.ones(2, 2, 64), atol=1e-5)


def test_per_object_heads_differ():
    """obj_idx selects the object's own output layer: same input, different objects -> different poses."""
    torch.manual_seed(0)
    net = CGAFNet(2, 64, 32, **SMALL).eval()
    b = _toy_batch(B=1, N=64)
    with torch.no_grad():
        o0 = net(b["img"], b["points"], b["choose"], torch.tensor([0]))
        o1 = net(b["img"], b["points"], b["choose"], torch.tensor([1]))
    assert not torch.allclose(o0["trans"], o1["trans"])
    assert torch.equal(o0["emb"], o1["emb"])  # features are shared, heads are not


def test_translation_is_point_plus_offset_in_metres():
    """With the translation head zeroed, the prediction is the observed point itself."""
    net = CGAFNet(1, 64, 32, **SMALL).eval()
    with torch.no_grad():
        net.heads.trans.out.weight.zero_()
        net.heads.trans.out.bias.zero_()
        b = _toy_batch(B=1, N=64, num_objects=1)
        out = net(b["img"], b["points"], b["choose"], b["obj_idx"])
    assert torch.allclose(out["trans"], b["points"], atol=1e-7)


def test_input_validation():
    net = CGAFNet(2, 64, 32, **SMALL)
    b = _toy_batch(B=2, N=64)
    args = [b["img"], b["points"], b["choose"], b["obj_idx"]]
    with pytest.raises(InputError, match="img"):
        net(torch.randn(2, 3, 40, 40), *args[1:])
    with pytest.raises(InputError, match="choose"):
        net(args[0], args[1], args[2] + 32 * 32, args[3])
    with pytest.raises(InputError, match="obj_idx"):
        net(*args[:3], torch.tensor([0, 2]))
    with pytest.raises(InputError, match="at least 10 points per crop"):
        net(args[0], args[1][:, :5], args[2][:, :5], args[3])
    with pytest.raises(InputError, match="num_points"):
        CGAFNet(2, 5, 32)


def test_sampled_colour_features_equal_dense_map():
    torch.manual_seed(0)
    enc = ColorEncoder(3, (8, 16, 16, 32), 16, (32, 16, 16, 16)).eval()
    for S in (32, 40):
        img = torch.randn(2, 3, S, S)
        choose = torch.randint(0, S * S, (2, 77))
        with torch.no_grad():
            dense = enc(img)
            assert dense.shape == (2, 16, S, S)
            assert torch.allclose(enc.sample(img, choose), gather_pixels(dense, choose).transpose(1, 2), atol=1e-5)


def test_fused_for_inference_matches_and_keeps_original():
    torch.manual_seed(0)
    net = CGAFNet(2, 64, 40, **SMALL)
    b = _toy_batch(B=2, N=64, S=40)
    with torch.no_grad():  # non-trivial BatchNorm statistics
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.normal_(0, 0.1)
                m.running_var.uniform_(0.5, 2.0)
    net.eval()
    keys = set(net.state_dict())
    fused = net.fused_for_inference()
    with torch.no_grad():
        a = net(b["img"], b["points"], b["choose"], b["obj_idx"])
        f = fused(b["img"], b["points"], b["choose"], b["obj_idx"])
    for k in ("rot", "trans", "conf"):
        assert torch.allclose(a[k], f[k], atol=1e-4), k
    assert set(net.state_dict()) == keys and not net.color.channels_last


def test_gradients_reach_every_parameter():
    torch.manual_seed(0)
    net = CGAFNet(2, 64, 32, **SMALL)
    b = _toy_batch(B=4, N=64)
    loss, _ = _add_conf_loss(net(b["img"], b["points"], b["choose"], b["obj_idx"]), b)
    loss.backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()
               or p.grad.abs().sum() == 0]
    assert not missing, missing
    groups = {n.split(".")[0] for n, _ in net.named_parameters()}
    assert groups == {"color", "geometry", "fusion", "global_feat", "heads"}


def test_training_on_toy_batch_reduces_add_loss():
    """A few hundred Adam steps with the project's ADD + confidence loss (eqs. 3/6) on fixed crops."""
    from cellpose6d.nn.losses import pose_confidence_loss

    torch.manual_seed(0)
    net = CGAFNet(2, 128, 32, **SMALL)
    b = _toy_batch(B=4, N=128)
    sym = torch.zeros(4, dtype=torch.bool)
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)

    def loss_of(out):
        return pose_confidence_loss(out, b["model"], b["R"], b["t"], sym)

    first = None
    for step in range(150):
        loss, info = loss_of(net(b["img"], b["points"], b["choose"], b["obj_idx"]))
        if first is None:
            first = info["dis"].mean().item()
            # the project's loss agrees with the plain per-point ADD written out here
            assert torch.allclose(info["dis"], _add_conf_loss(net(b["img"], b["points"], b["choose"],
                                                                  b["obj_idx"]), b)[1], atol=1e-6)
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    with torch.no_grad():
        _, info = loss_of(net(b["img"], b["points"], b["choose"], b["obj_idx"]))
    assert info["dis"].mean().item() < 0.2 * first, (first, info["dis"].mean().item())
    # the most confident point's pose is within a few mm on most training crops
    assert info["dis_best"].median().item() < 0.01, info["dis_best"]


def _box_library():
    import trimesh

    from cellpose6d.objects.library import build_model
    from cellpose6d.objects.model import ObjectLibrary

    return ObjectLibrary([build_model("box_a", 1, trimesh.creation.box((0.06, 0.04, 0.02)), n_points=200),
                          build_model("box_b", 2, trimesh.creation.box((0.05, 0.05, 0.03)), n_points=200)])


def _frame_with_instances():
    """A 120x160 depth/RGB frame: a tilted patch at ~0.5 m (instance 0) and a 3-pixel speck (1)."""
    import numpy as np

    from cellpose6d.types import CameraIntrinsics, Frame, Instance

    K = CameraIntrinsics(200.0, 200.0, 80.0, 60.0, 160, 120)
    depth = np.zeros((120, 160), np.float32)
    v, u = np.mgrid[0:120, 0:160]
    m0 = (u > 50) & (u < 100) & (v > 30) & (v < 80)
    depth[m0] = (0.5 + 0.001 * (u[m0] - 75)).astype(np.float32)
    m1 = np.zeros_like(m0)
    m1[10, 10:13] = True
    depth[m1] = 0.6
    rgb = (np.random.default_rng(0).random((120, 160, 3)) * 255).astype(np.uint8)
    frame = Frame(depth=depth, intrinsics=K, rgb=rgb)
    return frame, [Instance(m0, ["box_a"], instance_id=0), Instance(m1, ["box_b"], instance_id=1)]


@pytest.mark.parametrize("factory", ["rgbd", "depth"])
def test_estimator_wrapper_runs_through_registry(factory):
    import numpy as np

    from cellpose6d import registry
    from cellpose6d.estimate.cgaf import CGAFEstimator

    lib = _box_library()
    cls_factory = registry.resolve("estimator", f"cgaf-{factory}")
    assert cls_factory == getattr(CGAFEstimator, factory)
    net = CGAFNet(2, 64, 32, **SMALL)
    meta = {"crop": {"crop_size": 32, "num_points": 64, "min_points": 16}, "objects": ["box_a", "box_b"],
            "diameters": [lib["box_a"].diameter, lib["box_b"].diameter]}
    est = cls_factory(net=net, meta=meta, num_threads=1)
    assert est.name == f"cgaf-{factory}" and est.net is net  # a supplied net is not replaced by a fused copy
    frame, insts = _frame_with_instances()
    hyps = est.estimate(frame, insts, lib)
    assert [h.instance_id for h in hyps] == [0, 1]
    h0, h1 = hyps
    assert h0.T_cam_obj.shape == (4, 4) and 0 < h0.score < 1
    R = h0.T_cam_obj[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-5)
    assert abs(h0.T_cam_obj[2, 3] - 0.5) < 0.1  # near the patch (point + small offset)
    assert h1.score == 0 and "valid depth" in h1.notes[0]
    # fuse=True: the BatchNorm-folded copy gives the same poses
    est_f = cls_factory(net=net, meta=meta, num_threads=1, fuse=True)
    assert est_f.net is not net
    hf = est_f.estimate(frame, insts, lib)[0]
    assert np.allclose(hf.T_cam_obj, h0.T_cam_obj, atol=1e-4)


def test_train_smoke_run_and_checkpoint_roundtrip(tmp_path):
    """`cellpose6d train --estimator cgaf-depth` path: a 1-epoch toy run writes a checkpoint
    that CGAFEstimator.depth loads (fused copy) and runs on a toy frame."""
    import numpy as np

    from cellpose6d.estimate.cgaf import CGAFEstimator
    from cellpose6d.estimate.crops import CropConfig
    from cellpose6d.train.loop import TrainConfig
    from cellpose6d.train.run import DataSpec, run_training
    from cellpose6d.train.toy import toy_library, toy_samples
    from cellpose6d.types import Instance

    lib = toy_library()
    cfg = TrainConfig(epochs=1, batch_size=4, max_steps_per_epoch=2, threads=1, progress=False)
    m = run_training("cgaf-depth", lib, DataSpec(toy=3), tmp_path, cfg, CropConfig(crop_size=32, num_points=64),
                     net_kwargs=SMALL, train_refiner_too=False, log_echo=False)
    assert m["estimator_weights"] == "cgaf-depth.pt" and m["estimator_size_mb"] < 20
    est = CGAFEstimator.depth(weights=tmp_path / "cgaf-depth.pt", num_threads=1)
    assert est.net.color.channels_last  # loaded from weights -> fused inference copy
    s = toy_samples(lib, 1, seed=99)[0]
    g = s.gt[0]
    h = est.estimate(s.frame, [Instance(g.mask_visib, [lib[g.obj_id].name])], lib)[0]
    assert h.estimator == "cgaf-depth" and 0 < h.score < 1 and np.isfinite(h.T_cam_obj).all()

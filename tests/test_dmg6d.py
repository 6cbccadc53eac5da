"""DMG6D (``dmg6d-depth``): contract shapes, the depth stream, keypoint voting +
least squares on hand-made votes, the symmetric keypoint loss, input errors, real learning
on the toy set, and a ``cellpose6d train`` smoke run."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from cellpose6d import registry
from cellpose6d.data.bop import gt_instances
from cellpose6d.errors import InputError
from cellpose6d.estimate.crops import CropConfig
from cellpose6d.estimate.dmg6d import (DMG6DEstimator, DMG6DNet, depth_image_from_points, fit_pose,
                                       vote_keypoints)
from cellpose6d.eval.metrics import add_or_adds
from cellpose6d.geometry.rotations import random_rotations
from cellpose6d.train.loop import ObjectTensors, TrainConfig, evaluate_estimator, train_estimator
from cellpose6d.train.run import default_net_kwargs
from cellpose6d.train.toy import crop_net_meta, toy_datasets, toy_library

torch.set_num_threads(1)
TINY = DMG6DNet.tiny_kwargs()
CROP = CropConfig(crop_size=32, num_points=64, min_points=16, depth_window_m=0.08)


def _keypoints(n_obj=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [(torch.randn(8, 3, generator=g) * 0.03).tolist() for _ in range(n_obj)]


def _batch(B=3, N=64, S=32, n_obj=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(B, 3, S, S, generator=g), torch.randn(B, N, 3, generator=g) * 0.02,
            torch.randint(0, S * S, (B, N), generator=g), torch.arange(B) % n_obj)


def _rot(axis, deg):
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    if axis == "z":
        return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return torch.tensor([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


# ------------------------------------------------------------------------------ contract

def test_output_contract_shapes_and_ranges():
    torch.manual_seed(0)
    net = DMG6DNet(2, 64, 32, keypoints=_keypoints(), **TINY)
    out = net(*_batch())
    B, N, K = 3, 64, 8
    assert out["R"].shape == (B, N, 3, 3) and out["trans"].shape == (B, N, 3)
    assert out["conf"].shape == (B, N) and out["emb"].shape == (B, N, net.emb_dim)
    assert out["kp_offsets"].shape == (B, N, K, 3) and out["ctr_offsets"].shape == (B, N, 3)
    assert out["keypoints"].shape == (B, K + 1, 3) and out["pose_score"].shape == (B,)
    assert ((out["conf"] > 0) & (out["conf"] < 1)).all()
    assert ((out["pose_score"] > 0) & (out["pose_score"] < 1)).all()
    R = out["R"][:, 0]
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3).expand(B, 3, 3), atol=1e-5)
    assert torch.allclose(torch.linalg.det(R), torch.ones(B), atol=1e-5)
    # one fitted pose per crop, broadcast to every point; select_poses returns it
    assert torch.equal(out["R"], R[:, None].expand(B, N, 3, 3))
    Rs, ts, score = net.select_poses(out, {})
    assert torch.equal(Rs, R) and torch.equal(ts, out["trans"][:, 0]) and torch.equal(score, out["pose_score"])
    assert net.emb_dim == 2 * 16 + 32


class _Planted(torch.nn.Module):
    """A head replaced by fixed outputs (B, N, C): plants what the network predicts."""

    def __init__(self, value: torch.Tensor):
        super().__init__()
        self.value = value

    def forward(self, emb, obj_idx):
        return self.value


def test_forward_with_planted_votes_recovers_the_planted_poses():
    """The real forward (scaling of the offsets, votes = point + offset, confidence from the
    segmentation logit, mean shift, least squares, broadcast, select_poses) on planted head
    outputs: every inlier point votes exactly for the keypoints of a known pose; 10 of the
    64 points per crop vote 5 cm off with a segmentation logit of -12. The fitted poses are
    the planted ones."""
    torch.manual_seed(2)
    net = DMG6DNet(2, 64, 32, keypoints=_keypoints(), **TINY).eval()
    img, pts, choose, oi = _batch()
    B, N, K = 3, 64, 8
    R = torch.from_numpy(random_rotations(B, 5)).float()
    t = torch.tensor([[0.01, -0.02, 0.005], [0.0, 0.015, -0.01], [-0.02, 0.0, 0.02]])
    model = net.object_keypoints(oi)                                       # (B, K + 1, 3), centre last
    cam = torch.einsum("bij,bkj->bki", R, model) + t[:, None]              # keypoints of the planted pose
    off = cam[:, None] - pts[:, :, None]                                   # (B, N, K + 1, 3) exact offsets
    off[:, :10] += torch.tensor([0.05, 0.0, 0.0])                          # outlier votes
    logit = torch.full((B, N, 1), 4.0)
    logit[:, :10] = -12.0
    s = net.point_scale
    net.kp_head = _Planted(off[:, :, :K].reshape(B, N, 3 * K) * s)
    net.ctr_head = _Planted(off[:, :, K] * s)
    net.seg_head = _Planted(logit)
    with torch.no_grad():
        out = net(img, pts, choose, oi)
    assert torch.allclose(out["keypoints"], cam, atol=1e-5)
    assert torch.allclose(out["R"][:, 0], R, atol=1e-4) and torch.allclose(out["trans"][:, 0], t, atol=1e-5)
    Rs, ts, score = net.select_poses(out, {})
    assert torch.allclose(Rs, R, atol=1e-4) and torch.allclose(ts, t, atol=1e-5)
    assert bool((score > 0.8).all())                                       # all inlier votes agree


def test_gradients_reach_every_parameter():
    torch.manual_seed(0)
    lib = toy_library()
    objs = ObjectTensors.from_models(list(lib))
    net = DMG6DNet(2, 64, 32, **default_net_kwargs(DMG6DNet, list(lib)), **TINY)
    img, pts, choose, oi = _batch(B=4)
    R = torch.from_numpy(random_rotations(4, 0)).float()
    batch = {"points": pts, "obj_idx": oi, "R_gt": R, "t_gt": torch.zeros(4, 3)}
    loss, info = net.training_loss(net(img, pts, choose, oi), batch, objs, objs.points[oi][:, ::10])
    loss.backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()
               or p.grad.abs().sum() == 0]
    assert not missing, missing
    assert info["dis"].shape == (4,) and (info["dis"] > 0).all()
    # the optional pose term adds the fitted pose's ADD(-S) and back-propagates through the fit
    out = net(img, pts, choose, oi)
    plain, _ = net.training_loss(out, batch, objs, objs.points[oi][:, ::10])
    net.pose_weight = 0.5
    with_pose, info2 = net.training_loss(out, batch, objs, objs.points[oi][:, ::10])
    term = with_pose - plain
    assert term.item() == pytest.approx(0.5 * net.point_scale * info2["dis"].mean().item(), rel=1e-4)
    g = torch.autograd.grad(term, out["kp_offsets"])[0]
    assert torch.isfinite(g).all() and g.abs().sum() > 0


# ------------------------------------------------------------------------------ depth stream

def test_depth_image_scatters_averages_and_fills():
    S = 16
    pts = torch.zeros(1, 3, 3)
    pts[0, :, 2] = torch.tensor([0.01, 0.03, -0.02])       # centred depths (m)
    choose = torch.tensor([[5 * S + 5, 5 * S + 5, 12 * S + 12]])   # two points share pixel (5, 5)
    img = depth_image_from_points(pts, choose, S, point_scale=10.0, fill_sizes=(3,))
    assert img.shape == (1, 3, S, S)
    assert img[0, 0, 5, 5].item() == pytest.approx(0.2)    # mean of 0.1 and 0.3 (dm)
    assert img[0, 0, 12, 12].item() == pytest.approx(-0.2)
    assert img[0, 2].sum() == 2                             # sampled mask: 2 distinct pixels
    assert img[0, 1, 4, 6] == 1 and img[0, 0, 4, 6].item() == pytest.approx(0.2)   # 3x3 fill
    assert img[0, 1, 0, 0] == 0 and img[0, 0, 0, 0] == 0   # beyond the fill window: empty
    wide = depth_image_from_points(pts, choose, S, 10.0, fill_sizes=(3, 9, 17))
    assert wide[0, 1].sum() > img[0, 1].sum()


# ------------------------------------------------------------------------------ voting + least squares

def test_hand_worked_vote_and_fit():
    """Three keypoints + centre of a part rotated 90 deg about z and shifted; every point
    votes with the exact offsets, so the voted keypoints and the fitted pose are exact."""
    net = DMG6DNet(1, 8, 32, keypoints=[[[0.02, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.03]]],
                   keypoint_centres=[[0.0, 0.0, 0.0]], **TINY)
    # R_z(90): x -> y, y -> -x; t = (0.01, -0.02, 0.005)
    R = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    t = torch.tensor([0.01, -0.02, 0.005])
    cam_kps = torch.tensor([[0.01, 0.0, 0.005], [0.0, -0.02, 0.005], [0.01, -0.02, 0.035], [0.01, -0.02, 0.005]])
    model = net.object_keypoints(torch.tensor([0]))[0]
    assert torch.allclose(model @ R.T + t, cam_kps, atol=1e-7)   # the hand computation above
    pts = torch.randn(1, 8, 3, generator=torch.Generator().manual_seed(0)) * 0.02
    off = cam_kps[None, None] - pts[:, :, None]                   # (1, 8, 4, 3)
    fit = net.vote_and_fit(pts, off[:, :, :3], off[:, :, 3], torch.full((1, 8), 0.9), torch.tensor([0]))
    assert torch.allclose(fit["keypoints"][0], cam_kps, atol=1e-6)
    assert torch.allclose(fit["R"][0], R, atol=1e-5) and torch.allclose(fit["t"][0], t, atol=1e-6)
    assert torch.allclose(fit["agreement"], torch.ones(1, 4))


def test_exact_votes_recover_random_poses():
    g = torch.Generator().manual_seed(3)
    model = torch.randn(5, 9, 3, generator=g) * 0.03
    R = torch.from_numpy(random_rotations(5, 1)).float()
    t = torch.randn(5, 3, generator=g) * 0.02
    cam = model @ R.transpose(1, 2) + t[:, None]
    pts = torch.randn(5, 40, 3, generator=g) * 0.02
    votes = cam[:, None] + 0 * pts[:, :, None]
    kps, agree = vote_keypoints(votes, torch.rand(5, 40, generator=g), torch.full((5,), 0.005))
    Rf, tf = fit_pose(model, kps)
    assert torch.allclose(Rf, R, atol=1e-5) and torch.allclose(tf, t, atol=1e-6)
    assert torch.allclose(agree, torch.ones(5, 9))


def test_mean_shift_ignores_outlier_votes():
    """30 % of the points vote 5 cm off: the plain mean is pulled away, mean shift is not."""
    g = torch.Generator().manual_seed(0)
    true = torch.tensor([[[0.01, 0.02, 0.0]]])                      # (1, 1, 3): one keypoint
    votes = true.expand(1, 100, 3).clone() + torch.randn(1, 100, 3, generator=g) * 0.001
    votes[:, :30] += torch.tensor([0.05, 0.0, 0.0])
    votes = votes.unsqueeze(2)                                       # (1, 100, 1, 3)
    conf = torch.ones(1, 100)
    mean, _ = vote_keypoints(votes, conf, torch.tensor([0.005]), iters=0)
    shifted, agree = vote_keypoints(votes, conf, torch.tensor([0.005]), iters=3)
    assert (mean[0, 0] - true[0, 0]).norm() > 0.01
    assert (shifted[0, 0] - true[0, 0]).norm() < 0.001
    assert 0.6 < agree.item() < 0.75                                 # ~70 % of the votes agree
    # confidence weights act too: outliers with conf ~0 barely move even the plain mean
    conf[:, :30] = 1e-4
    weighted, _ = vote_keypoints(votes, conf, torch.tensor([0.005]), iters=0)
    assert (weighted[0, 0] - true[0, 0]).norm() < 0.001


def test_keypoint_loss_takes_the_closest_symmetric_target():
    """Offsets exact for T_gt @ S (S = 180 deg about z): zero keypoint loss when S is one of
    the object's symmetries, a large one when the object has none."""
    net = DMG6DNet(1, 32, 32, keypoints=_keypoints(1), **TINY)
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(1, 32, 3, generator=g) * 0.02
    R_gt, t_gt = _rot("x", 30)[None], torch.tensor([[0.0, 0.01, 0.0]])
    Sz = torch.eye(4)
    Sz[:3, :3] = _rot("z", 180)
    model = net.object_keypoints(torch.tensor([0]))                  # (1, 9, 3)
    cam = (model @ Sz[:3, :3].T) @ R_gt[0].T + t_gt                 # keypoints of T_gt @ S
    off = cam[:, None] - pts[:, :, None]
    base = torch.randn(1, 100, 3, generator=g) * 0.02
    base[:, :32] = (pts - t_gt[:, None]) @ R_gt[0]                  # the points lie on the "surface"
    surface = torch.cat([base, base @ Sz[:3, :3].T], dim=1)          # a surface with the symmetry S
    out = {"kp_offsets": off[:, :, :8], "ctr_offsets": off[:, :, 8], "seg_logit": torch.full((1, 32), 8.0),
           "R": (R_gt @ Sz[:3, :3])[:, None].expand(1, 32, 3, 3), "trans": t_gt[:, None].expand(1, 32, 3)}
    batch = {"points": pts, "obj_idx": torch.tensor([0]), "R_gt": R_gt, "t_gt": t_gt}

    def objs(sym_T, symmetric):
        return ObjectTensors(points=surface, symmetric=torch.tensor([symmetric]), diameters=torch.tensor([0.1]),
                             sym_T=sym_T, keypoints=model[:, :8], discrete_only=torch.tensor([symmetric]),
                             n_sym=torch.tensor([sym_T.shape[1]]))

    sym = objs(torch.stack([torch.eye(4), Sz])[None], True)
    loss, info = net.training_loss(out, batch, sym, surface[:, ::4])
    assert info["kp"].item() < 1e-5 and info["seg"].item() < 1e-3
    assert info["dis"].item() < 1e-3          # ADD-S of the symmetric pose
    _, info_plain = net.training_loss(out, batch, objs(torch.eye(4)[None, None], False), surface[:, ::4])
    assert info_plain["kp"].item() > 0.1       # offsets wrong by up to 2 keypoint radii (dm units)
    assert info_plain["dis"].item() > 0.005


# ------------------------------------------------------------------------------ errors, kwargs

def test_bad_inputs_raise_input_error():
    net = DMG6DNet(2, 64, 32, keypoints=_keypoints(), **TINY)
    img, pts, choose, oi = _batch(B=2)
    with pytest.raises(InputError, match="img"):
        net(torch.randn(2, 3, 40, 40), pts, choose, oi)
    with pytest.raises(InputError, match="points"):
        net(img, pts[..., :2], choose, oi)
    with pytest.raises(InputError, match="choose"):
        net(img, pts, choose + 32 * 32, oi)
    with pytest.raises(InputError, match="obj_idx"):
        net(img, pts, choose, torch.tensor([0, 2]))
    with pytest.raises(InputError, match="keypoints"):
        DMG6DNet(2, 64, 32)
    with pytest.raises(InputError, match="per object"):
        DMG6DNet(2, 64, 32, keypoints=_keypoints(1))


def test_default_net_kwargs_carry_the_library_keypoints():
    lib = toy_library()
    kw = default_net_kwargs(DMG6DNet, list(lib))
    assert set(kw) == {"keypoints", "keypoint_centres"}
    assert json.loads(json.dumps(kw)) == kw                        # checkpoint-meta safe
    for m, k, c in zip(lib, kw["keypoints"], kw["keypoint_centres"]):
        assert np.allclose(k, m.keypoints) and np.allclose(c, m.keypoint_centre) and len(k) == 8
    net = DMG6DNet(2, 64, 32, **kw, **TINY)
    assert torch.allclose(net.object_keypoints(torch.tensor([1]))[0, :8].double(),
                          torch.from_numpy(lib["toy_wedge"].keypoints), atol=1e-6)
    from cellpose6d.estimate.cgaf import CGAFNet
    assert "keypoints" not in default_net_kwargs(CGAFNet, list(lib))   # other networks unchanged


# ------------------------------------------------------------------------------ learning

def _meta(lib, kw):
    return crop_net_meta(DMG6DNet, "dmg6d", "depth", lib, kw, CROP)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    ts = toy_datasets(CROP, "depth")
    lib, samples, train_ds, val_ds, objs = ts.library, ts.samples, ts.train_ds, ts.val_ds, ts.objs
    kw = {"num_objects": 2, "num_points": CROP.num_points, "crop_size": CROP.crop_size,
          **default_net_kwargs(DMG6DNet, list(lib)), **TINY}
    torch.manual_seed(0)
    net = DMG6DNet(**kw)
    before = evaluate_estimator(net, val_ds, objs, lib.names)
    out = tmp_path_factory.mktemp("dmg6d")
    cfg = TrainConfig(epochs=20, batch_size=8, lr=3e-3, loss_points=64, progress=False)
    meta = train_estimator(net, _meta(lib, kw), train_ds, val_ds, objs, cfg, out / "est.pt", log=lambda m: None)
    est = DMG6DEstimator.depth(weights=out / "est.pt", num_threads=None)
    return dict(lib=lib, samples=samples, val_ds=val_ds, objs=objs, before=before, meta=meta, est=est, n_val=ts.n_val)


def test_loss_falls_and_heldout_pose_error_shrinks(trained):
    hist = trained["meta"]["history"]
    assert min(h["loss"] for h in hist[-3:]) < 0.85 * hist[0]["loss"], [h["loss"] for h in hist]
    assert trained["n_val"] >= 10
    after = evaluate_estimator(trained["est"].net, trained["val_ds"], trained["objs"], trained["lib"].names)
    before = trained["before"]
    # 20 short epochs on ~56 instances: the translation (centre votes) is learned, rotation barely.
    assert after["mean_add_m"] < 0.92 * before["mean_add_m"], (before, after)
    assert after["mean_te_m"] < 0.8 * before["mean_te_m"], (before, after)


def test_trained_network_through_registry_and_estimate(trained):
    lib, est = trained["lib"], trained["est"]
    assert registry.resolve("estimator", "dmg6d-depth") == DMG6DEstimator.depth
    assert est.name == "dmg6d-depth" and not est.needs_rgb
    errs, te = [], []
    for s in trained["samples"][-8:]:
        insts, _ = gt_instances(s, lib)
        from cellpose6d.types import Frame

        hyps = est.estimate(Frame(depth=s.frame.depth, intrinsics=s.frame.intrinsics), insts, lib)  # no RGB
        assert [h.instance_id for h in hyps] == list(range(len(s.gt)))
        for h, g in zip(hyps, s.gt):
            m = lib[g.obj_id]
            R = h.T_cam_obj[:3, :3]
            assert 0 < h.score < 1 and np.allclose(R @ R.T, np.eye(3), atol=1e-5) and np.linalg.det(R) > 0
            assert h.crop.emb.shape[-1] == est.net.emb_dim
            errs.append(add_or_adds(R, h.T_cam_obj[:3, 3], g.T_cam_obj[:3, :3], g.T_cam_obj[:3, 3], m.points,
                                    m.adds_symmetric))
            te.append(np.linalg.norm(h.T_cam_obj[:3, 3] - g.T_cam_obj[:3, 3]))
    assert np.mean(te) < 0.8 * trained["before"]["mean_te_m"]
    assert np.mean(errs) < trained["before"]["mean_add_m"]


def test_train_cli_smoke(tmp_path):
    from cellpose6d.cli import main

    out = tmp_path / "run"
    args = ["train", "--estimator", "dmg6d-depth", "--objects", "toy", "--toy", "6", "--check-frames", "2", "--tiny",
            "--crop-size", "32", "--num-points", "64", "--max-steps", "2", "--batch-size", "4", "--threads", "1",
            "--no-progress", "--epochs", "1", "--refiner-epochs", "1", "--out", str(out)]
    assert main(args) == 0
    for f in ("dmg6d-depth.pt", "dmg6d-depth-refiner.pt", "manifest.json"):
        assert (out / f).is_file(), f
    m = json.loads((out / "manifest.json").read_text())
    assert m["estimator"] == "dmg6d-depth" and 0 <= m["check"]["results"]["learned"]["add(s)_0.1d"] <= 1
    est = registry.create("estimator", "dmg6d-depth", weights=out / "dmg6d-depth.pt", num_threads=None)
    assert isinstance(est.net, DMG6DNet) and est.net.tiny_kwargs()["img_widths"] == tuple(est.meta["net_kwargs"]["img_widths"])
    assert len(est.meta["net_kwargs"]["keypoints"]) == 2

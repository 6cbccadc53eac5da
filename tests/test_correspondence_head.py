"""The correspondence-posed rows of PixelFusionNet, their loss, warm starts and oversampling."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from cellpose6d.errors import CheckpointError, InputError
from cellpose6d.estimate.crops import CropConfig
from cellpose6d.estimate.cgaf import CGAFNet
from cellpose6d.estimate.pixelfusion import PixelFusionNet
from cellpose6d.geometry.kabsch import kabsch_torch
from cellpose6d.geometry.rotations import quat_to_matrix_torch
from cellpose6d.weights import save_checkpoint
from cellpose6d.train.loop import _loader
from cellpose6d.nn.losses import pose_confidence_loss
from cellpose6d.train.run import warm_start

torch.set_num_threads(1)


def _net(coord_objects=(0,), seed=0, cls=PixelFusionNet):
    torch.manual_seed(seed)
    return cls(2, 64, 32, coord_objects=coord_objects, **cls.tiny_kwargs()).eval()


def _inputs(B=4, N=64, S=32):
    g = torch.Generator().manual_seed(3)
    return (torch.randn(B, 3, S, S, generator=g), torch.randn(B, N, 3, generator=g) * 0.03,
            torch.randint(0, S * S, (B, N), generator=g), torch.tensor([0, 1, 0, 1][:B]))


class _Planted(torch.nn.Module):
    """A head replaced by a fixed output: plants what the network predicts."""

    def __init__(self, value: torch.Tensor):
        super().__init__()
        self.value = value

    def forward(self, *args):
        return self.value


def _plant_coords(net, coords: torch.Tensor) -> None:
    """Make the network's coordinate head predict ``coords`` (B, N, 3) m for every object."""
    B, N, _ = coords.shape
    v = coords * net.point_scale
    if isinstance(net, PixelFusionNet):     # 1x1 convs: (B, 3 x objects, N), one group per object
        net.coord_head = _Planted(v.transpose(1, 2).repeat(1, net.num_objects, 1))
    else:                                   # per-object linear head on (B, N, D): (B, N, 3)
        net.heads.coords = _Planted(v)


@pytest.mark.parametrize("cls", [PixelFusionNet, CGAFNet])
def test_planted_exact_coordinates_pose_the_coord_rows_and_other_rows_keep_their_quaternions(cls):
    """The observed points are object points x moved by known poses (R_b, t_b); with the
    coordinate head planted to predict x exactly, the correspondence-posed rows (object 0)
    get exactly (R_b, t_b) at every point, whatever the confidences; object 1's rows keep
    their per-point regressed poses."""
    img, _, choose, oi = _inputs()
    g = torch.Generator().manual_seed(5)
    x = torch.randn(4, 64, 3, generator=g) * 0.03
    R = torch.stack([_rot(40), _rot(-25, 0), _rot(120, 1), _rot(10)])
    t = torch.tensor([[0.01, 0.0, 0.02], [0.0, -0.01, 0.0], [-0.02, 0.01, 0.005], [0.0, 0.0, 0.01]])
    pts = torch.einsum("bij,bnj->bni", R, x) + t[:, None]
    net = _net(cls=cls)
    _plant_coords(net, x)
    with torch.no_grad():
        out = net(img, pts, choose, oi)
    assert out["coord_rows"].tolist() == [True, False, True, False]
    for b in (0, 2):
        assert torch.allclose(out["R"][b], R[b].expand(64, 3, 3), atol=1e-5)
        assert torch.allclose(out["trans"][b], t[b].expand(64, 3), atol=1e-6)
    for b in (1, 3):
        assert torch.allclose(out["R"][b], quat_to_matrix_torch(out["rot"][b]), atol=1e-6)
        assert not torch.allclose(out["R"][b, 0], out["R"][b, 1])   # per-point poses differ
        assert not torch.allclose(out["R"][b, 0], R[b], atol=1e-2)


@pytest.mark.parametrize("cls", [PixelFusionNet, CGAFNet])
def test_a_network_without_coord_objects_has_no_coord_head(cls):
    net = _net(coord_objects=(), cls=cls)
    assert not any("coord" in k for k in net.state_dict())
    img, pts, choose, oi = _inputs()
    with torch.no_grad():
        assert "coords" not in net(img, pts, choose, oi)


def _rot(deg, axis=2):
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    R = np.eye(3)
    i, j = [k for k in range(3) if k != axis]
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return torch.tensor(R, dtype=torch.float32)


def test_loss_of_exact_correspondences_is_only_the_confidence_term_and_grows_with_their_error():
    g = torch.Generator().manual_seed(0)
    B, N, M = 2, 50, 40
    model = torch.randn(B, M, 3, generator=g) * 0.03
    x_obj = torch.randn(B, N, 3, generator=g) * 0.03                  # object coords of the observed points
    R_gt = torch.stack([_rot(30), _rot(-70, 0)])
    t_gt = torch.tensor([[0.01, 0.0, 0.02], [-0.02, 0.01, 0.0]])
    points = torch.einsum("bij,bnj->bni", R_gt, x_obj) + t_gt[:, None]
    conf = torch.full((B, N), 0.5)

    def loss_for(coords):
        R, t = kabsch_torch(coords, points, conf)
        out = {"R": R[:, None].expand(B, N, 3, 3), "trans": t[:, None].expand(B, N, 3), "conf": conf,
               "coords": coords, "coord_rows": torch.tensor([True, True])}
        return pose_confidence_loss(out, model, R_gt, t_gt, torch.tensor([False, False]), 0.015, points=points)

    loss0, info0 = loss_for(x_obj)
    assert float(info0["dis_best"].max()) < 1e-6                       # Kabsch recovers the GT pose
    assert float(loss0) == pytest.approx(-0.015 * np.log(0.5), abs=1e-6)
    loss1, _ = loss_for(x_obj + 0.005 * torch.randn(B, N, 3, generator=g))
    assert float(loss1) > float(loss0) + 1e-3
    with pytest.raises(InputError, match="observed points"):
        out = {"R": torch.eye(3).expand(B, N, 3, 3), "trans": torch.zeros(B, N, 3), "conf": conf,
               "coords": x_obj, "coord_rows": torch.tensor([True, True])}
        pose_confidence_loss(out, model, R_gt, t_gt, torch.tensor([False, False]))


def _save(tmp_path, net, **meta):
    m = {"architecture": "pixelfusion", "modality": "rgbd", "objects": ["a", "b"],
         "crop": {"crop_size": 32, "num_points": 64}, **meta}
    p = tmp_path / "w.pt"
    save_checkpoint(p, net.state_dict(), m)
    return p


def test_warm_start_loads_matching_layers_and_leaves_new_ones(tmp_path):
    old = _net(coord_objects=(), seed=1)
    p = _save(tmp_path, old)
    new = _net(coord_objects=(0,), seed=2)
    head_before = new.coord_head[1].weight.clone()
    logs = []
    warm_start(new, p, "pixelfusion", "rgbd", ["a", "b"], CropConfig(crop_size=32, num_points=64), logs.append)
    assert torch.equal(new.heads.rot[1].weight, old.heads.rot[1].weight)
    assert torch.equal(new.coord_head[1].weight, head_before)
    assert "coord_head" in logs[0]


@pytest.mark.parametrize("meta, what", [({"objects": ["a", "c"]}, "objects"), ({"modality": "depth"}, "modality"),
                                        ({"architecture": "cgaf"}, "architecture"),
                                        ({"crop": {"crop_size": 48, "num_points": 64}}, "crop_size")])
def test_warm_start_refuses_another_network(tmp_path, meta, what):
    p = _save(tmp_path, _net(coord_objects=()), **meta)
    with pytest.raises(CheckpointError, match=what):
        warm_start(_net(), p, "pixelfusion", "rgbd", ["a", "b"], CropConfig(crop_size=32, num_points=64), print)


class _Patches(torch.utils.data.Dataset):
    def __init__(self, idx):
        self.patches = [type("P", (), {"obj_index": i})() for i in idx]

    def __len__(self):
        return len(self.patches)

    def __getitem__(self, i):
        return torch.tensor(self.patches[i].obj_index)


def test_oversampling_draws_the_named_object_k_times_as_often_and_is_seeded():
    ds = _Patches([0] * 100 + [1] * 100)

    def draw(seed):
        return torch.cat(list(_loader(ds, 20, seed, {0: 3.0})))

    a = draw(5)
    assert len(a) == len(ds) and torch.equal(a, draw(5))
    share = float((torch.cat([draw(s) for s in range(10)]) == 0).float().mean())
    assert share == pytest.approx(0.75, abs=0.04)


def test_patches_without_enough_usable_points_are_dropped():
    from cellpose6d.train.data import InstancePatch, usable_patches

    cfg = CropConfig(crop_size=32, num_points=64, min_points=32, depth_window_m=0.1)
    P = 48
    depth = np.full((P, P), 5000, np.uint16)                      # 0.5 m in 0.1 mm units

    def patch(n_px):
        mask = np.zeros((P, P), bool)
        mask.flat[np.linspace(P * 10, P * 38, n_px).astype(int)] = True
        return InstancePatch(depth, None, mask, np.array([500.0, 500.0, P / 2, P / 2]), np.array([P / 2, P / 2, 40.0]),
                             np.eye(4), 0, 1.0)

    kept, dropped = usable_patches([patch(200), patch(10), patch(40)], cfg)
    assert dropped == 1 and [int(p.mask.sum()) for p in kept] == [200, 40]

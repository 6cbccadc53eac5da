"""Centre-voting segmenter with a stride-1 class head (``out_stride`` 1): the network's output
shapes and start, stride-1 targets of a wall one pixel wide, training only the stride-1
branch, and an untrained stride-1 segmenter end to end on a toy frame."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from cellpose6d.data.bop import BopSample, GTInstance
from cellpose6d.errors import CheckpointError, InputError
from cellpose6d.segment.centervote import CenterVoteNet, CenterVoteSegmenter, stride2_probs
from cellpose6d.train.segmenter import SegTrainConfig, load_init, sample_targets, train_segmenter
from cellpose6d.train.toy import toy_library
from cellpose6d.types import CameraIntrinsics, Frame
from cellpose6d.weights import load_checkpoint

W, H = 128, 96
K = CameraIntrinsics(120.0, 120.0, 64.0, 48.0, W, H)
TINY = {"widths": [8, 8, 16, 16], "dec_widths": [16, 8, 8, 8], "ppm_bins": [1]}
WALL_U = 41  # an odd column: a stride-2 nearest resize keeps the even ones only


def _wall_sample(rng: np.random.Generator) -> BopSample:
    """A table at 0.8 m, a 'toy_bracket' wall one pixel wide (column WALL_U, rows 20-69) and a
    'toy_wedge' block 20 x 20 px, both 4 cm above the table."""
    depth = np.full((H, W), 0.80, np.float32) + rng.normal(0, 0.0005, (H, W)).astype(np.float32)
    rgb = np.full((H, W, 3), 90, np.uint8)
    wall = np.zeros((H, W), bool)
    wall[20:70, WALL_U] = True
    block = np.zeros((H, W), bool)
    block[30:50, 80:100] = True
    gt = []
    for k, (m, obj, col) in enumerate(((wall, 1, (200, 80, 60)), (block, 2, (60, 120, 200)))):
        depth[m] = 0.76
        rgb[m] = col
        gt.append(GTInstance(obj, np.eye(4), m, 1.0, k))
    return BopSample(0, 0, Frame(depth=depth, intrinsics=K, rgb=rgb), gt)


def _names():
    lib = toy_library()
    return lib, [m.name for m in lib], {int(m.obj_id): m.name for m in lib}


def test_stride1_network_shapes_start_and_loading():
    torch.manual_seed(0)
    a = CenterVoteNet(9, 3, **TINY).eval()
    assert not any(k.startswith("fine") for k in a.state_dict())  # the shipped layout, unchanged
    b = CenterVoteNet(9, 3, out_stride=1, **TINY)
    fresh = load_init(b, a.state_dict(), "a")
    assert fresh and all(k.startswith("fine") for k in fresh)
    b.eval()
    x = torch.rand(2, 9, H, W)
    with torch.no_grad():
        la, oa = a(x)
        lb, ob = b(x)
    assert la.shape == (2, 3, H // 2, W // 2) and lb.shape == (2, 3, H, W) and ob.shape == (2, 3, H // 2, W // 2)
    assert torch.equal(oa, ob)
    # the correction's head starts at zero: the upsampled stride-2 logits
    up = F.interpolate(la, size=(H, W), mode="bilinear", align_corners=False)
    assert torch.allclose(up, lb, atol=1e-6)
    with pytest.raises(CheckpointError):
        load_init(CenterVoteNet(9, 4, out_stride=1, **TINY), a.state_dict(), "a")  # another class count
    with pytest.raises(InputError):
        CenterVoteNet(9, 3, out_stride=4)


def test_stride1_targets_keep_a_wall_the_stride2_targets_lose():
    _, names, idn = _names()
    s = _wall_sample(np.random.default_rng(0))
    t2 = sample_targets(s, names, idn, (W, H))
    t1 = sample_targets(s, names, idn, (W, H), target_stride=1)
    assert "cls1" not in t2 and t1["cls1"].shape == (H, W) and t1["wpix1"].shape == (H, W)
    for k in ("img8", "img16", "cls", "off", "wpix"):
        assert np.array_equal(t1[k], t2[k])
    bracket = 1 + names.index("toy_bracket")
    assert (t2["cls"] == bracket).sum() == 0  # the 1-px wall falls between the stride-2 samples
    assert (t1["cls1"][20:70, WALL_U] == bracket).all() and (t1["cls1"] == bracket).sum() == 50
    assert ((t1["wpix1"] > 0) == (t1["cls1"] > 0)).all()
    # per-part weights on the stride-2 scale: the 400-px block as a 100-px one at stride 2
    assert float(t1["wpix1"][40, 90]) == pytest.approx(1.0, abs=1e-3)
    with pytest.raises(InputError):
        sample_targets(s, names, idn, (W, H), target_stride=4)


def test_stride2_probs_keeps_a_cell_with_one_part_pixel():
    p = torch.zeros(3, 4, 4)
    p[0] = 1.0
    p[:, 1, 1] = torch.tensor([0.1, 0.6, 0.3])  # one part pixel in the top-left cell
    p2, bg = stride2_probs(p, (2, 2))
    assert p2.shape == (3, 2, 2) and bg.shape == (4, 4) and bg.dtype == np.float32
    assert torch.allclose(p2.sum(0), torch.ones(2, 2))
    assert float(p2[0, 0, 0]) == pytest.approx(0.1) and float(p2[0, 1, 1]) == 1.0
    assert float(p2[1, 0, 0] / p2[2, 0, 0]) == pytest.approx(2.0)


@pytest.fixture(scope="module")
def stride1_run(tmp_path_factory) -> tuple[Path, Path]:
    """(a tiny stride-2 checkpoint, a stride-1 checkpoint trained from it with only the
    stride-1 branch learning), a few batches each on toy frames."""
    lib, names, idn = _names()
    rng = np.random.default_rng(1)
    items = [sample_targets(_wall_sample(rng), names, idn, (W, H), target_stride=1) for _ in range(8)]
    data = {k: np.stack([it[k] for it in items]) for k in items[0]}
    out = tmp_path_factory.mktemp("cv1")
    cfg = SegTrainConfig(epochs=1, batch_size=4, lr=1e-2, seed=0, threads=1, input_size=(W, H), progress=False,
                         augment=False)
    w2 = train_segmenter("centervote-rgbd", lib, data, out / "s2", cfg, net_kwargs=dict(TINY))
    cfg1 = SegTrainConfig(epochs=1, batch_size=4, lr=1e-2, seed=1, threads=1, input_size=(W, H), progress=False,
                          augment=False, fine_only=True)
    w1 = train_segmenter("centervote-rgbd", lib, data, out / "s1", cfg1, net_kwargs=TINY | {"out_stride": 1}, init=w2)
    with pytest.raises(InputError, match="stride-1 targets"):
        stride2 = {k: v for k, v in data.items() if k not in ("cls1", "wpix1")}
        train_segmenter("centervote-rgbd", lib, stride2, out / "bad", cfg1, net_kwargs=TINY | {"out_stride": 1}, init=w2)
    return w2, w1


def test_fine_only_training_leaves_the_stride2_network_as_loaded(stride1_run):
    w2, w1 = stride1_run
    a, b = load_checkpoint(w2)["state_dict"], load_checkpoint(w1)
    assert b["meta"]["net_kwargs"]["out_stride"] == 1 and "fine_ce" in b["meta"]["history"][0]
    sb = b["state_dict"]
    assert set(sb) - set(a) and all(k.startswith("fine") for k in set(sb) - set(a))
    for k, v in a.items():
        assert torch.equal(v, sb[k]), k
    assert float(sb["fine_cls.weight"].abs().sum()) > 0  # the stride-1 head learnt


def test_stride1_segmenter_runs_end_to_end_on_a_toy_frame(stride1_run):
    _, w1 = stride1_run
    lib = toy_library()
    s = _wall_sample(np.random.default_rng(5))
    seg = CenterVoteSegmenter(modality="rgbd", weights=w1, min_pixels=5, min_area_frac=0.0, min_class_prob=0.0)
    maps = seg.predict_maps(s.frame)
    assert maps["probs"].shape == (3, H // 2, W // 2) and maps["bg_fine"].shape == (H, W)
    assert np.allclose(maps["probs"].sum(0), 1.0, atol=1e-5)
    out = seg.segment(s.frame, lib)
    assert isinstance(out, list)
    for inst in out:
        assert inst.mask.shape == (H, W) and inst.mask.dtype == bool and inst.obj_ids[0] in ("toy_bracket", "toy_wedge")
    # a stride-1 mask follows the stride-1 background map: no pixel where it says background
    bg = maps["bg_fine"]
    for inst in out:
        assert (bg[inst.mask] < 0.5).all()


def test_train_cli_stride1_caches_and_refusals(tmp_path, capsys):
    from cellpose6d.cli import main as cli_main

    base = ["train", "--segmenter", "centervote-rgbd", "--objects", "toy", "--synth", "2", "--workers", "1",
            "--seg-width", "64", "--seg-height", "48", "--tiny", "--epochs", "1", "--batch-size", "2",
            "--check-frames", "0", "--no-progress"]
    rc = cli_main(base + ["--seg-fine-only", "--out", str(tmp_path / "bad")])
    assert rc != 0 and "--seg-fine-only" in capsys.readouterr().err
    assert cli_main(base + ["--seg-out-stride", "1", "--out", str(tmp_path / "s1")]) == 0
    caches = sorted(p.name for p in (tmp_path / "s1").glob("cache-*.npz"))
    assert caches == ["cache-s1000-n2-t1.npz"]  # never the name of a stride-2 cache
    with np.load(tmp_path / "s1" / caches[0]) as z:
        assert z["cls1"].shape == (2, 48, 64) and z["cls"].shape == (2, 24, 32)
    meta = load_checkpoint(tmp_path / "s1" / "centervote-rgbd.pt")["meta"]
    assert meta["net_kwargs"]["out_stride"] == 1

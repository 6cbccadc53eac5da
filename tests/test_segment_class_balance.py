"""Class-balanced object-class loss of the centre-voting segmenter's training: the per-class
weights from pixel frequencies, the weighted term against its definition, the setting kept in
the checkpoint, unweighted training unchanged, and the cache loader."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from cellpose6d.errors import InputError
from cellpose6d.segment.centervote import CenterVoteNet
from cellpose6d.train.segmenter import (SegTrainConfig, class_pixel_weights, load_cache, segmenter_loss,
                                        train_segmenter)
from cellpose6d.train.toy import toy_library
from cellpose6d.weights import load_checkpoint

TINY = {"widths": [8, 8, 8, 8], "dec_widths": [8, 8, 8, 8], "ppm_bins": [1]}


def test_class_weights_follow_the_rarity_of_each_class_hand_worked():
    cls = np.zeros((4, 8), np.uint8)
    cls[0, :6] = 1  # class 0 (target 1): 6 pixels, class 1: 2 pixels, class 2 absent
    cls[1, :2] = 2
    w = class_pixel_weights(cls, 3, 0.5)
    # f = (0.75, 0.25, 0): w ~ f^-0.5 = (1.1547, 2.0), the absent class clipped to 4 x their mean
    raw = np.array([0.75 ** -0.5, 0.25 ** -0.5])
    scale = 0.75 * raw[0] + 0.25 * raw[1]
    assert w[:2] == pytest.approx(raw / scale, rel=1e-9)
    assert w[2] == pytest.approx(4.0 * raw.mean() / scale, rel=1e-9)
    assert 0.75 * w[0] + 0.25 * w[1] == pytest.approx(1.0)
    assert np.array_equal(class_pixel_weights(cls, 3, 0.0)[:2], np.ones(2))
    with pytest.raises(InputError):
        class_pixel_weights(cls, 3, -0.5)


def _batch(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    cls = torch.randint(0, 4, (2, 6, 8), generator=g)
    logits = torch.randn(2, 4, 6, 8, generator=g)
    off = torch.randn(2, 3, 6, 8, generator=g)
    off_t = torch.randn(2, 3, 6, 8, generator=g)
    wpix = torch.rand(2, 6, 8, generator=g) * (cls > 0)
    return logits, off, cls, off_t, wpix


def test_weighted_object_term_is_the_weighted_mean_and_no_weights_is_the_unweighted_loss():
    logits, off, cls, off_t, wpix = _batch()
    base, parts = segmenter_loss(logits, off, cls, off_t, wpix, 2.0)
    same, parts1 = segmenter_loss(logits, off, cls, off_t, wpix, 2.0, obj_weights=None)
    assert float(base) == float(same) and parts == parts1
    fg = cls > 0
    ce = F.cross_entropy(logits[:, 1:].permute(0, 2, 3, 1)[fg], cls[fg] - 1, reduction="none")
    w = torch.tensor([0.5, 1.0, 3.0])
    _, pw = segmenter_loss(logits, off, cls, off_t, wpix, 2.0, obj_weights=w)
    wy = w[cls[fg] - 1]
    assert pw["class"] == pytest.approx(float((wy * ce).sum() / wy.sum()), rel=1e-5)
    assert pw["class"] != pytest.approx(parts["class"], rel=1e-3)
    assert pw["ce"] == parts["ce"] and pw["offset"] == parts["offset"]  # only the object-class term moves


def test_class_balanced_loss_falls_on_a_tiny_batch():
    torch.set_num_threads(1)  # two OpenMP threads on a shared 2-core machine run many times slower
    torch.manual_seed(0)
    net = CenterVoteNet(9, 4, **TINY)
    x = torch.rand(2, 9, 32, 48)
    cls = torch.zeros(2, 16, 24, dtype=torch.long)
    cls[:, 2:12, 2:14] = 1
    cls[:, 4:6, 16:18] = 3  # a rare class
    off_t = torch.zeros(2, 3, 16, 24)
    wpix = (cls > 0).float()
    w = torch.from_numpy(class_pixel_weights(cls.numpy(), 3, 0.5).astype(np.float32))
    assert w[2] > w[0]
    opt = torch.optim.Adam(net.parameters(), 5e-3)
    first = last = None
    for _ in range(30):
        logits, off = net(x)
        loss, parts = segmenter_loss(logits, off, cls, off_t, wpix, 2.0, obj_weights=w)
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = parts["class"] if first is None else first
        last = parts["class"]
    assert last < 0.5 * first


def _data(n: int = 4, h: int = 16, w: int = 24):
    rng = np.random.default_rng(0)
    cls = np.zeros((n, h // 2, w // 2), np.uint8)
    cls[:, 1:5, 1:6] = 1
    cls[:, 5:7, 7:9] = 2
    return {"img8": rng.integers(0, 255, (n, 6, h, w)).astype(np.uint8),
            "img16": rng.random((n, 3, h, w)).astype(np.float16), "cls": cls,
            "off": np.zeros((n, 3, h // 2, w // 2), np.float16), "wpix": (cls > 0).astype(np.float16)}


def _train(tmp_path, balance: float, sub: str):
    cfg = SegTrainConfig(epochs=1, batch_size=2, lr=1e-3, seed=0, threads=1, input_size=(24, 16), progress=False,
                         augment=False, class_balance=balance)
    return train_segmenter("centervote-rgbd", toy_library(), _data(), tmp_path / sub, cfg, net_kwargs=TINY)


def test_setting_and_weights_round_trip_through_the_checkpoint_and_zero_trains_as_before(tmp_path):
    a = load_checkpoint(_train(tmp_path, 0.5, "a"), fmt="cellpose6d-segmenter/1")
    assert a["meta"]["train"]["class_balance"] == 0.5
    cw = a["meta"]["class_weights"]
    assert set(cw) == {m.name for m in toy_library()} and cw["toy_wedge"] > cw["toy_bracket"]
    assert SegTrainConfig(**{k: tuple(v) if k == "input_size" else v for k, v in a["meta"]["train"].items()}
                          ).class_balance == 0.5
    b = load_checkpoint(_train(tmp_path, 0.0, "b"), fmt="cellpose6d-segmenter/1")
    c = load_checkpoint(_train(tmp_path, 0.0, "c"), fmt="cellpose6d-segmenter/1")
    assert "class_weights" not in b["meta"]
    for k in b["state_dict"]:  # unweighted training is deterministic; the weighted one learns otherwise
        assert torch.equal(b["state_dict"][k], c["state_dict"][k]), k
    assert any(not torch.equal(a["state_dict"][k], b["state_dict"][k]) for k in b["state_dict"]
               if b["state_dict"][k].is_floating_point())


def test_old_training_configs_rebuild_with_the_unweighted_default():
    old = {k: v for k, v in SegTrainConfig().__dict__.items() if k != "class_balance"}
    assert SegTrainConfig(**old).class_balance == 0.0


def test_load_cache_concatenates_the_files_in_order(tmp_path):
    rng = np.random.default_rng(1)
    a = {"cls": rng.integers(0, 8, (3, 4, 5)).astype(np.uint8), "off": rng.random((3, 3, 4, 5)).astype(np.float16)}
    b = {"cls": rng.integers(0, 8, (2, 4, 5)).astype(np.uint8), "off": rng.random((2, 3, 4, 5)).astype(np.float16)}
    np.savez(tmp_path / "a.npz", **a)
    np.savez(tmp_path / "b.npz", **b)
    got = load_cache([tmp_path / "a.npz", tmp_path / "b.npz"])
    for k in a:
        assert got[k].dtype == a[k].dtype and np.array_equal(got[k], np.concatenate([a[k], b[k]]))
    np.savez(tmp_path / "c.npz", cls=a["cls"])
    with pytest.raises(InputError):
        load_cache([tmp_path / "a.npz", tmp_path / "c.npz"])


def test_train_cli_takes_the_class_balance_and_refuses_a_negative_one(tmp_path, capsys):
    from cellpose6d.cli import main as cli_main
    from cellpose6d.train.cli import add_arguments
    import argparse

    p = argparse.ArgumentParser()
    add_arguments(p)
    args = p.parse_args(["--segmenter", "centervote-rgbd", "--objects", "toy", "--synth", "2", "--out", "x",
                         "--seg-class-balance", "0.5"])
    assert args.seg_class_balance == 0.5
    rc = cli_main(["train", "--segmenter", "centervote-rgbd", "--objects", "toy", "--synth", "2",
                   "--seg-class-balance", "-1", "--out", str(tmp_path / "run")])
    assert rc != 0 and "--seg-class-balance must be >= 0" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()  # refused before rendering

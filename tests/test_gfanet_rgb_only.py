"""GFA-Net's RGB-only path: estimator, Pipeline and ``cellpose6d predict`` on frames without
depth, and the typed errors for missing modalities and foreign weights.

Path tests: the networks are tiny and untrained (their poses are not judged, only where the
pixels come from, that depth is never read, and what the stages do without it)."""
from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from cellpose6d import registry
from cellpose6d.cli import main
from cellpose6d.config import PipelineConfig
from cellpose6d.data.bop import BopDataset, gt_instances, read_results_csv
from cellpose6d.errors import CheckpointError, StageError
from cellpose6d.estimate.crops import CropConfig, box_affine, mask_box
from cellpose6d.estimate.gfanet import GFANet, GFANetEstimator, rgb_crop
from cellpose6d.objects.library import load_builtin
from cellpose6d.pipeline import Pipeline
from cellpose6d.train.toy import crop_net_meta, toy_library, toy_samples
from cellpose6d.types import Frame, Instance
from cellpose6d.weights import save_checkpoint

torch.set_num_threads(1)
CROP = CropConfig(crop_size=32, num_points=64, min_points=16)


def _checkpoint(path: Path, lib, seed: int = 0, dead_weights: bool = False) -> Path:
    """A tiny untrained GFA-Net checkpoint for ``lib``; ``dead_weights``: all PnP weights 0."""
    torch.manual_seed(seed)
    kw = {"num_objects": len(lib), "num_points": CROP.num_points, "crop_size": CROP.crop_size,
          **GFANet.tiny_kwargs()}
    net = GFANet(**kw)
    if dead_weights:
        with torch.no_grad():
            net.head.out.weight[..., 3] = 0.0
            net.head.out.bias[:, 3] = -1e4   # sigmoid -> exactly 0: PnP has nothing to solve
    save_checkpoint(path, net.state_dict(), crop_net_meta(GFANet, "gfanet", "rgbd", lib, kw, CROP))
    return path


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    lib = toy_library()
    d = tmp_path_factory.mktemp("gfa-rgb")
    samples = toy_samples(lib, 3, seed=7)
    return dict(lib=lib, samples=samples, est=GFANetEstimator.rgbd(weights=_checkpoint(d / "t.pt", lib),
                                                                   num_threads=None))


def _rgb_only(frame: Frame) -> Frame:
    return dataclasses.replace(frame, depth=None)


def test_rgb_crop_pixels_come_from_the_mask_and_k_crop_is_the_crop_camera():
    H, W = 60, 80
    mask = np.zeros((H, W), bool)
    mask[10:30, 20:34] = True          # 20 x 14 px
    mask[12, 20] = False
    rgb = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    fx, fy, cx, cy = 500.0, 510.0, 39.5, 29.5
    box = mask_box(mask, CROP.margin)
    c = rgb_crop(rgb, fx, fy, cx, cy, mask, box, CROP)
    assert c.n_valid == int(mask.sum()) and c.choose.shape == (CROP.num_points,)
    assert np.array_equal(c.points, np.zeros((CROP.num_points, 3), np.float32)) and np.array_equal(c.centroid, 0 * c.centroid)
    # every chosen crop pixel maps back (inverse of x' = s u + b) to a mask pixel
    s, bu, bv = box_affine(box, CROP.crop_size)
    u = np.round((c.choose % CROP.crop_size - bu) / s).astype(int)
    v = np.round((c.choose // CROP.crop_size - bv) / s).astype(int)
    assert mask[v, u].mean() > 0.95, mask[v, u].mean()   # rounding at the mask edge may miss by a pixel
    # K_crop projects a 3-D point where the box map sends its image projection
    X = np.array([0.01, -0.004, 0.6])
    u0, v0 = fx * X[0] / X[2] + cx, fy * X[1] / X[2] + cy
    kc = c.K_crop
    assert np.allclose([kc[0] * X[0] / X[2] + kc[2], kc[1] * X[1] / X[2] + kc[3]], [s * u0 + bu, s * v0 + bv])
    # too few mask pixels: a reason, not a crop
    small = np.zeros((H, W), bool)
    small[5:8, 5:8] = True
    assert "only 9 mask pixels" in rgb_crop(rgb, fx, fy, cx, cy, small, mask_box(small, 0.1), CROP)


def test_estimator_reads_no_depth(toy):
    """Same poses bitwise with and without depth; valid rotations; no refiner features."""
    lib, est = toy["lib"], toy["est"]
    assert not est.needs_depth and est.needs_rgb
    n = 0
    for s in toy["samples"]:
        insts, _ = gt_instances(s, lib)
        with_depth = est.estimate(s.frame, insts, lib)
        without = est.estimate(_rgb_only(s.frame), insts, lib)
        assert [h.instance_id for h in without] == [i.instance_id for i in insts]
        for a, b in zip(with_depth, without):
            assert np.array_equal(a.T_cam_obj, b.T_cam_obj) and a.score == b.score
            R = b.T_cam_obj[:3, :3]
            assert np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0
            assert b.crop is None  # nothing for the learned refiner: no observed points
            n += b.score > 0
    assert n > 0


def test_missing_modality_is_a_stage_error_naming_it(toy, tmp_path):
    lib, est, s = toy["lib"], toy["est"], toy["samples"][0]
    insts, _ = gt_instances(s, lib)
    depth_only = dataclasses.replace(s.frame, rgb=None)
    with pytest.raises(StageError, match="needs RGB"):
        est.estimate(depth_only, insts, lib)
    # a depth estimator given a frame without depth, through the Pipeline and directly
    classical = Pipeline(lib, None, PipelineConfig.classical().replace(segmenter="gt"))
    with pytest.raises(StageError, match="'fpfh' needs depth"):
        classical.run(_rgb_only(s.frame), insts)
    with pytest.raises(StageError, match="'fpfh' needs depth"):
        classical.estimate(_rgb_only(s.frame), insts)
    from cellpose6d.estimate.crops import repo_weights_dir

    if (repo_weights_dir() / "pixelfusion-depth.pt").is_file():
        with pytest.raises(StageError, match="pixelfusion-depth needs depth"):
            registry.create("estimator", "pixelfusion-depth").estimate(_rgb_only(s.frame), insts, lib)
    cfg = PipelineConfig.classical().replace(
        segmenter="gt", estimator={"name": "gfanet-rgbd", "params": {"weights": str(_checkpoint(tmp_path / "g.pt", lib))}})
    with pytest.raises(StageError, match="gfanet-rgbd.*needs RGB"):
        Pipeline(lib, None, cfg).run(depth_only, insts)


def test_weights_for_another_library_or_network_are_checkpoint_errors(toy, tmp_path):
    builtin = load_builtin()
    s = toy["samples"][0]
    insts, _ = gt_instances(s, toy["lib"])
    with pytest.raises(CheckpointError, match="none of them is in the library"):
        toy["est"].estimate(_rgb_only(s.frame), [Instance(insts[0].mask, [], instance_id=0)], builtin)
    with pytest.raises(CheckpointError, match="trained for"):
        GFANetEstimator.rgbd(weights=_checkpoint(tmp_path / "t.pt", toy["lib"]), objects=["flange"])
    from cellpose6d.estimate.crops import repo_weights_dir

    other = repo_weights_dir() / "pixelfusion-rgbd.pt"
    if other.is_file():
        with pytest.raises(CheckpointError):
            GFANetEstimator.rgbd(weights=other)


def test_pipeline_without_depth_skips_verification_and_depth_checks_with_notes(toy, tmp_path):
    lib, s = toy["lib"], toy["samples"][1]
    insts, _ = gt_instances(s, lib)
    est = {"name": "gfanet-rgbd", "params": {"weights": str(_checkpoint(tmp_path / "g.pt", lib))}}
    cfg = PipelineConfig().replace(segmenter="gt", estimator=est, refiner="icp-p2p")
    with Pipeline(lib, None, cfg) as p:
        res = p.run(_rgb_only(s.frame), insts)
    assert sorted(r.instance_id for r in res) == sorted(i.instance_id for i in insts)
    for r in res:
        assert r.verification is None and not r.grasp_ready
        assert any("verification skipped: the frame has no depth" in n for n in r.notes), r.notes
        assert any("pose not refined" in n for n in r.notes), r.notes   # ICP had no points
        assert not any("fallback to" in n for n in r.notes)
    # PnP fails everywhere (all weights 0): the depth-needing fallback is skipped with a note
    dead = {"name": "gfanet-rgbd", "params": {"weights": str(_checkpoint(tmp_path / "d.pt", lib, dead_weights=True))}}
    with Pipeline(lib, None, cfg.replace(estimator=dead)) as p:
        res = p.run(_rgb_only(s.frame), insts)
    assert res and all(r.score == 0.0 for r in res)
    assert all(any("fallback fpfh skipped: it needs depth" in n for n in r.notes) for r in res), [r.notes for r in res]


def test_predict_on_an_rgb_only_bop_dataset(tmp_path, capsys):
    data = tmp_path / "data"
    assert main(["synth", "--objects", "builtin", "--frames", "2", "--seed", "4", "--out", str(data),
                 "--min-parts", "3", "--max-parts", "3", "--width", "320", "--height", "240", "--no-progress"]) == 0
    for d in data.rglob("depth"):
        shutil.rmtree(d)
    ds = BopDataset(data)
    assert all(s.frame.depth is None and s.frame.rgb is not None for s in ds.samples())
    cfg = PipelineConfig().replace(
        estimator={"name": "gfanet-rgbd", "params": {"weights": str(_checkpoint(tmp_path / "g.pt", load_builtin()))}})
    cfg_path = tmp_path / "rgb.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg.to_dict()))
    out = tmp_path / "pred.csv"
    assert main(["predict", "--dataset", str(data), "--masks", "gt", "--objects", "builtin", "--config",
                 str(cfg_path), "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    rows = read_results_csv(out)
    n_gt = sum(1 for s in BopDataset(data).samples() for g in s.gt if g.mask_visib is not None and g.mask_visib.any())
    assert len(rows) == n_gt == 6
    for r in rows:
        assert np.allclose(r.R @ r.R.T, np.eye(3), atol=1e-6)


def test_train_cli_crop_jitter_reaches_the_run_and_the_weights_run_rgb_only(tmp_path, capsys):
    args = ["train", "--estimator", "gfanet-rgbd", "--objects", "toy", "--toy", "6", "--tiny", "--crop-size", "32",
            "--num-points", "64", "--max-steps", "2", "--batch-size", "4", "--epochs", "1", "--no-refiner",
            "--check-frames", "0", "--threads", "1", "--no-progress"]
    assert main(args + ["--crop-jitter", "0.2", "--out", str(tmp_path / "bad")]) == 2
    assert "--crop-jitter wants SHIFT,SCALE" in capsys.readouterr().err
    assert main(args + ["--crop-jitter", "0.6,0.2", "--out", str(tmp_path / "bad2")]) == 2
    assert "0 <= SHIFT < 0.5" in capsys.readouterr().err
    out = tmp_path / "run"
    assert main(args + ["--crop-jitter", "0.2,0.25", "--out", str(out)]) == 0
    import json

    m = json.loads((out / "manifest.json").read_text())
    assert m["augment"]["shift"] == 0.2 and m["augment"]["scale"] == 0.25
    lib = toy_library()
    est = GFANetEstimator.rgbd(weights=out / "gfanet-rgbd.pt", num_threads=None)
    s = toy_samples(lib, 1, seed=11)[0]
    insts, _ = gt_instances(s, lib)
    hyps = est.estimate(_rgb_only(s.frame), insts, lib)
    assert len(hyps) == len(insts) and all(np.isfinite(h.T_cam_obj).all() for h in hyps)

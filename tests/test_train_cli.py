"""`cellpose6d train` end to end on a tiny toy run: files, manifest, resume, loading the result."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cellpose6d import registry
from cellpose6d.cli import main
from cellpose6d.data.bop import gt_instances
from cellpose6d.errors import ConfigError
from cellpose6d.refine.learned import LearnedRefiner
from cellpose6d.estimate.crops import estimator_class
from cellpose6d.train.run import install_weights
from cellpose6d.train.toy import toy_library, toy_samples

torch.set_num_threads(1)
ARGS = ["train", "--estimator", "pixelfusion-depth", "--objects", "toy", "--toy", "10", "--check-frames", "3", "--tiny", "--crop-size", "32",
        "--num-points", "64", "--max-steps", "2", "--batch-size", "4", "--threads", "1", "--no-progress",
        "--refiner-epochs", "1"]


def test_train_command_end_to_end_and_resume(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(ARGS + ["--out", str(out), "--epochs", "1"]) == 0
    for f in ("pixelfusion-depth.pt", "pixelfusion-depth_last.pt", "pixelfusion-depth-refiner.pt", "patches.npz",
              "manifest.json", "train.log"):
        assert (out / f).is_file(), f
    m = json.loads((out / "manifest.json").read_text())
    assert m["estimator"] == "pixelfusion-depth" and m["objects"] == ["toy_bracket", "toy_wedge"]
    assert m["command"].startswith("cellpose6d ") and m["seed"] == 0 and m["n_train_instances"] > 0
    assert m["estimator_size_mb"] < 20 and m["refiner_size_mb"] < 20
    assert set(m["refiner_val"]) == {"iters_0", "iters_1", "iters_2", "iters_4"}
    assert m["check"]["frames"] == 3 and set(m["check"]["results"]) == {"initial", "learned"}
    assert 0 <= m["check"]["results"]["learned"]["add(s)_0.1d"] <= 1
    assert "trained pixelfusion-depth" in capsys.readouterr().out

    # Resume: continues after epoch 1 instead of starting over.
    assert main(ARGS + ["--out", str(out), "--epochs", "2", "--resume"]) == 0
    log = (out / "train.log").read_text()
    assert "loaded" in log and "resumed after epoch 1" in log and "estimator epoch 2/2" in log
    assert "estimator epoch 1/2" not in log

    # The outputs are what the registry loads by default names.
    lib = toy_library()
    est = registry.create("estimator", "pixelfusion-depth", weights=out / "pixelfusion-depth.pt", num_threads=None)
    ref = LearnedRefiner(weights=out / "pixelfusion-depth-refiner.pt", num_threads=None)
    s = toy_samples(lib, 1, seed=99)[0]
    insts, _ = gt_instances(s, lib)
    hyps = ref.refine(s.frame, insts, est.estimate(s.frame, insts, lib), lib)
    assert len(hyps) == len(insts) and all(np.isfinite(h.T_cam_obj).all() for h in hyps)


def test_train_rejects_non_learned_estimators(tmp_path, capsys):
    with pytest.raises(ConfigError, match="not a trainable"):
        estimator_class("fpfh")
    assert main(["train", "--estimator", "fpfh", "--objects", "toy", "--toy", "2", "--out", str(tmp_path)]) == 2
    assert "not a trainable" in capsys.readouterr().err


def test_train_reuses_patches_of_another_run(tmp_path):
    first = tmp_path / "a"
    assert main(ARGS + ["--out", str(first), "--epochs", "1", "--no-refiner"]) == 0
    second = tmp_path / "b"
    args = [a if a != "pixelfusion-depth" else "pixelfusion-rgbd" for a in ARGS]
    i = args.index("--toy")
    args = args[:i] + ["--patches", str(first / "patches.npz")] + args[i + 2:]
    assert main(args + ["--out", str(second), "--epochs", "1", "--no-refiner"]) == 0
    m = json.loads((second / "manifest.json").read_text())
    assert "reusing" in (second / "train.log").read_text() and "toy" in m["data"]
    assert m["check"]["source"] == "toy"
    dest = install_weights(second, "pixelfusion-rgbd", dest=tmp_path / "weights")
    assert (dest / "pixelfusion-rgbd.pt").is_file() and (dest / "pixelfusion-rgbd.manifest.json").is_file()

"""Shipped weights (objects/weights/): they load for the built-in parts, stay within the size
budget, and reproduce their manifest's check figure (fresh frames, seed CHECK_SEED).
Skipped where no weights have been installed yet."""
from __future__ import annotations

import json

import pytest
import torch

from cellpose6d import registry
from cellpose6d.estimate.crops import repo_weights_dir
from cellpose6d.refine.learned import LearnedRefiner
from cellpose6d.train.run import DataSpec, run_check

torch.set_num_threads(1)


@pytest.mark.parametrize("name", ["pixelfusion-rgbd", "pixelfusion-depth", "cgaf-rgbd", "cgaf-depth", "gfanet-rgbd",
                                  "dmg6d-depth"])
def test_shipped_weights_reproduce_manifest(name):
    d = repo_weights_dir()
    w, r, m = d / f"{name}.pt", d / f"{name}-refiner.pt", d / f"{name}.manifest.json"
    if not (w.is_file() and m.is_file()):
        pytest.skip(f"no shipped weights for {name} in {d}")
    man = json.loads(m.read_text())
    assert w.stat().st_size < 20e6 and (not r.is_file() or r.stat().st_size < 20e6)
    from cellpose6d.objects.library import load_builtin

    lib = load_builtin(with_grasps=False)
    chk = man.get("check")
    # The check at the torch thread count it was made with (the check's own, else the training's):
    # the network's outputs differ with it at float rounding, which RANSAC / argmax can amplify.
    threads = int((chk or {}).get("threads") or man.get("train_config", {}).get("threads") or 1)
    before = torch.get_num_threads()
    est = registry.create("estimator", name, weights=w, objects=man["objects"], num_threads=threads)
    assert est.key == man["estimator_sha256_16"] and torch.get_num_threads() == before
    ref = LearnedRefiner(weights=r, num_threads=threads) if r.is_file() else None
    if chk is None:
        pytest.skip(f"{name}: manifest has no check figure")
    toy = chk["source"] == "toy"
    spec = DataSpec(synth=0 if toy else 1, toy=1 if toy else 0, min_visib=chk["min_visib"],
                    look=chk.get("look", "default"))
    again = run_check(est, ref, lib, spec, chk["frames"])
    assert torch.get_num_threads() == before
    for stage, v in chk["results"].items():
        assert abs(again["results"][stage]["add(s)_0.1d"] - v["add(s)_0.1d"]) <= 0.03, (stage, again, chk)

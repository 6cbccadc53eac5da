"""examples/real_sensor_check.sh end to end at a tiny budget, on a small BOP dataset the test
writes itself (two built-in parts, their BOP models folder, a ``test`` split with GT masks):
render, train, predict with GT masks, score; a second, fresh run gives the same renders,
weights and poses."""
from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from cellpose6d.data.bop import BopDataset, read_results_csv
from cellpose6d.data.synth.config import SynthConfig
from cellpose6d.data.synth.generator import generate_dataset
from cellpose6d.objects.library import load_builtin

SCRIPT = Path(__file__).resolve().parents[1] / "examples" / "real_sensor_check.sh"


def _cli() -> str:
    exe = Path(sys.executable).parent / "cellpose6d"
    found = str(exe) if exe.is_file() else shutil.which("cellpose6d")
    if found is None or shutil.which("bash") is None:
        pytest.skip("needs bash and the cellpose6d command")
    return found


def _run(models: Path, data: Path, out: Path, cli: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "FRAMES": "2", "EPOCHS": "1", "THREADS": "1", "MAX_FRAMES": "1", "CELLPOSE6D": cli,
           "PYTHON": sys.executable}
    return subprocess.run(["bash", str(SCRIPT), str(models), str(data), str(out)], env=env, capture_output=True,
                          text=True, timeout=600)


def test_recipe_trains_on_renders_and_writes_bop_results(tmp_path):
    cli = _cli()
    lib = load_builtin(with_grasps=False).subset(["hex_nut", "flange"])
    data = tmp_path / "ds"
    cfg = SynthConfig(split="test", views_per_scene=2, max_parts=3, rgb_ext=".png")
    generate_dataset(lib, data, 2, seed=77, config=cfg, progress=False)  # writes data/models too
    out = tmp_path / "out"
    r = _run(data / "models", data, out, cli)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]

    with (out / "results.csv").open() as fh:
        header = next(csv.reader(fh))
    assert header == ["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]
    rows = read_results_csv(out / "results.csv")
    first = BopDataset(data)[0]  # MAX_FRAMES=1: the first image only, one estimate per GT part
    assert len(rows) == len(first.gt) > 0
    assert {(x.scene_id, x.im_id) for x in rows} == {(first.scene_id, first.im_id)}
    assert {x.obj_id for x in rows} <= {m.obj_id for m in lib}
    for x in rows:  # proper rotations, translations in front of the camera
        assert np.allclose(x.R @ x.R.T, np.eye(3), atol=1e-5) and 0.1 < x.t_m[2] < 3.0
    blob = torch.load(out / "train" / "pixelfusion-depth.pt", weights_only=True)
    assert blob
    meta = json.loads((out / "synth" / "synth_config.json").read_text())
    assert meta["config"]["sensor"] == "mixed" and meta["config"]["look"]["enabled"] is True
    assert meta["seed"] == 1000 and meta["n_frames"] == 2  # training renders: their own seed, never the dataset
    scores = json.loads((out / "scores.json").read_text())
    assert scores["n_frames"] == 1 and scores["n"] == len(first.gt) and scores["n_missing"] == 0
    assert 0 <= scores["add(s)_0.1d"] <= 100 and (out / "pipeline.yaml").is_file()

    # deterministic: a fresh run renders, trains and predicts the same
    out2 = tmp_path / "out2"
    again = _run(data / "models", data, out2, cli)
    assert again.returncode == 0, again.stderr[-3000:]
    w1 = blob["state_dict"]
    w2 = torch.load(out2 / "train" / "pixelfusion-depth.pt", weights_only=True)["state_dict"]
    assert w1.keys() == w2.keys() and all(torch.equal(w1[k], w2[k]) for k in w1)
    assert (out / "synth" / "train_synth" / "000000" / "depth" / "000000.png").read_bytes() == \
        (out2 / "synth" / "train_synth" / "000000" / "depth" / "000000.png").read_bytes()
    rows2 = read_results_csv(out2 / "results.csv")
    for a, b in zip(rows, rows2, strict=True):
        assert (a.obj_id, a.score) == (b.obj_id, b.score)
        np.testing.assert_array_equal(a.R, b.R)
        np.testing.assert_array_equal(a.t_m, b.t_m)


def test_recipe_refuses_a_folder_without_bop_models(tmp_path):
    cli = _cli()
    r = _run(tmp_path, tmp_path, tmp_path / "out", cli)
    assert r.returncode == 2 and "models_info.json" in r.stderr

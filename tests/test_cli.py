"""The ``demo``, ``estimate``, ``predict`` and ``profile`` commands through the real entry point
(``cellpose6d.cli.main``) on two generated frames of the built-in parts: files written, CSV /
JSON contents parsed and checked against the generated ground truth, and ``profile --masks
auto`` reporting exactly the poses ``predict --masks auto`` writes."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from cellpose6d.cli import main
from cellpose6d.data.bop import BopDataset, read_results_csv
from cellpose6d.objects.library import load_builtin

W, H = 320, 240


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> Path:
    """Two 320x240 frames of one pile of three built-in parts (BOP format)."""
    out = tmp_path_factory.mktemp("cli") / "data"
    assert main(["synth", "--objects", "builtin", "--frames", "2", "--seed", "3", "--out", str(out),
                 "--min-parts", "3", "--max-parts", "3", "--width", str(W), "--height", str(H),
                 "--no-progress"]) == 0
    return out


def _rotation_ok(R: np.ndarray) -> bool:
    return np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.isclose(np.linalg.det(R), 1.0, atol=1e-6)


def test_predict_with_gt_masks_writes_one_good_row_per_part(synth, tmp_path, capsys):
    out = tmp_path / "pred.csv"
    assert main(["predict", "--dataset", str(synth), "--masks", "gt", "--objects", "builtin", "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    rows = read_results_csv(out)
    samples = {(s.scene_id, s.im_id): s for s in BopDataset(synth)}
    n_gt = sum(1 for s in samples.values() for g in s.gt if g.mask_visib is not None and g.mask_visib.any())
    assert len(rows) == n_gt == 6
    lib = load_builtin()
    near = 0
    for r in rows:
        assert 0.0 <= r.score <= 1.0 and _rotation_ok(r.R) and 0.2 < r.t_m[2] < 2.0
        gts = [g for g in samples[(r.scene_id, r.im_id)].gt if g.obj_id == r.obj_id]
        assert gts, f"object {r.obj_id} is not in image {r.im_id}"
        d = min(np.linalg.norm(g.T_cam_obj[:3, 3] - r.t_m) for g in gts)
        near += d < 0.1 * lib[r.obj_id].diameter
    assert near >= 5  # given the true masks, the product default finds (nearly) every part
    assert len({r.time_s for r in rows if r.im_id == rows[0].im_id}) == 1  # one time per image (BOP)


def test_profile_auto_masks_reports_the_poses_predict_writes(synth, tmp_path):
    """Same frames, same estimator / refiner / masks: the profiler's BOP CSV holds the rows of
    ``predict`` (pose and verification score of every instance), because it runs the
    pipeline's own stages and choice."""
    from cellpose6d.config import PipelineConfig

    pred = tmp_path / "pred.csv"
    assert main(["predict", "--dataset", str(synth), "--masks", "auto", "--objects", "builtin",
                 "--out", str(pred)]) == 0
    d = PipelineConfig.product_default()
    assert not d.estimator.params and not d.refiner.params  # the profile flags below name them fully
    est, ref = d.estimator.name, d.refiner.name
    out = tmp_path / "prof"
    assert main(["profile", "--dataset", str(synth), "--objects", "builtin", "--masks", "auto", "--estimators", est,
                 "--refiners", ref, "--out", str(out), "--quiet", "--no-bop", "--metric-workers", "0",
                 "--threads", str(d.num_threads)]) == 0  # the networks' float sums depend on the thread count
    s = json.loads((out / "summary.json").read_text())
    prof = read_results_csv(s["files"]["bop_csv"][f"{est}/{ref}"])

    def key(r):
        return (r.scene_id, r.im_id, r.obj_id, round(r.score, 9))

    a, b = sorted(read_results_csv(pred), key=key), sorted(prof, key=key)
    assert len(a) == len(b) >= 3
    for x, y in zip(a, b):
        assert key(x) == key(y)
        np.testing.assert_allclose(x.R, y.R, atol=1e-6)
        np.testing.assert_allclose(x.t_m, y.t_m, atol=1e-6)  # metres; ICP threads may move the last bits
    lat = s["combinations"][0]["latency_ms"]["per_frame"]
    assert lat["verify"]["median"] > 0 and lat["total"]["median"] > lat["estimate"]["median"]


def test_estimate_on_image_files_writes_results_and_overlay(synth, tmp_path, capsys):
    from cellpose6d.cell import default_cell

    smp = BopDataset(synth)[0]
    scene = synth / "train_synth" / f"{smp.scene_id:06d}"
    depth, rgb = scene / "depth" / f"{smp.im_id:06d}.png", scene / "rgb" / f"{smp.im_id:06d}.jpg"
    cell = default_cell().with_camera(smp.frame.intrinsics, smp.frame.T_base_cam)
    cell_yaml = tmp_path / "cell.yaml"
    cell_yaml.write_text(yaml.safe_dump(cell.to_dict()))
    out = tmp_path / "est"
    # the generator writes depth in 0.1 mm units (as YCB-V): 1e-4 m per unit
    assert main(["estimate", "--depth", str(depth), "--depth-scale", "0.0001", "--rgb", str(rgb),
                 "--cell", str(cell_yaml), "--out", str(out)]) == 0
    printed = [ln for ln in capsys.readouterr().out.splitlines() if "grasp-ready" in ln]
    res = json.loads((out / "results.json").read_text())
    assert len(res) == len(printed) >= 2
    names = {m.name for m in load_builtin()}
    z = smp.frame.depth[smp.frame.depth > 0]
    for r in res:
        T = np.array(r["T_cam_obj"])
        assert r["object"] in names and 0.0 <= r["score"] <= 1.0 and _rotation_ok(T[:3, :3])
        assert z.min() - 0.2 < T[2, 3] < z.max() + 0.2  # the part sits where the camera saw something
        np.testing.assert_allclose(np.array(r["T_base_obj"]), smp.frame.T_base_cam @ T, atol=1e-9)
        for g in r["grasps"]:
            assert g["width_m"] > 0 and np.array(g["T_cam_tcp"]).shape == (4, 4)
    img = cv2.imread(str(out / "overlay.png"))
    assert img is not None and img.shape[:2] == (H, W)
    assert main(["estimate", "--depth", str(tmp_path / "missing.png"), "--cell", str(cell_yaml)]) == 2


def test_demo_prints_its_table_and_writes_overlay_and_ply(tmp_path, capsys):
    import trimesh

    out = tmp_path / "demo"
    assert main(["demo", "--parts", "3", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    summary = next(ln for ln in text.splitlines() if "within 0.1 diameter" in ln)
    n_ok, n = (int(x) for x in summary.split()[0].split("/"))
    assert n >= 2 and n_ok >= 2  # the shipped default finds most of three well separated parts
    img = cv2.imread(str(out / "overlay.png"))
    assert img is not None and img.ndim == 3 and img.shape[0] > 100
    ply = trimesh.load(out / "scene.ply")
    assert len(ply.vertices) > 1000

"""Paired profiler: metrics vs hand-computed values, pairing, resume, skipped combinations,
Ray == serial, metric worker == in-process, report files. A tiny BOP dataset (two boxes,
ray-cast depth) is built per module."""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh

from cellpose6d.data.bop import BopDataset, BopSceneWriter, GTInstance, read_results_csv
from cellpose6d.errors import ConfigError, DatasetError
from cellpose6d.eval import scoring
from cellpose6d.eval.profiling import engines
from cellpose6d.eval.profiling.frame import pipeline_sample, pose_hash, profile_sample
from cellpose6d.eval.profiling.run import run_profile, select_frames
from cellpose6d.eval.profiling.spec import Combination, ProfileConfig, StageSpec
from cellpose6d.eval.profiling.stages import Stages
from cellpose6d.geometry.rotations import perturb_pose
from cellpose6d.geometry.transforms import make_pose
from cellpose6d.render.raycast import Renderer
from cellpose6d.types import CameraIntrinsics, Frame

BOX_MM = {1: (60.0, 40.0, 30.0), 2: (100.0, 20.0, 20.0)}
W, H = 160, 120
K = CameraIntrinsics(300.0, 300.0, 80.0, 60.0, W, H)


def _rot(rng):
    from scipy.spatial.transform import Rotation
    return Rotation.from_rotvec(rng.normal(size=3) * 0.6).as_matrix()


def make_tiny_bop(root: Path, n_frames: int = 3, seed: int = 7) -> Path:
    """BOP dataset at root: models/ (two boxes, mm) + test/000001 with n_frames ray-cast frames."""
    models = root / "models"
    models.mkdir(parents=True)
    info, meshes = {}, []
    for oid, ext in BOX_MM.items():
        m = trimesh.creation.box(extents=ext)
        m.export(models / f"obj_{oid:06d}.ply")
        lo = m.bounds[0]
        info[str(oid)] = {"diameter": float(np.linalg.norm(ext)), "min_x": lo[0], "min_y": lo[1], "min_z": lo[2],
                          "size_x": ext[0], "size_y": ext[1], "size_z": ext[2]}
        meshes.append(trimesh.creation.box(extents=np.array(ext) / 1000.0))
    (models / "models_info.json").write_text(json.dumps(info))
    rng = np.random.default_rng(seed)
    table = trimesh.creation.box(extents=(1.0, 1.0, 0.01))
    table.apply_translation((0, 0, 0.56))
    r = Renderer(meshes)
    w = BopSceneWriter(root / "test" / "000001")
    for im in range(n_frames):
        poses = [make_pose(_rot(rng), (-0.045 + 0.01 * rng.normal(), 0.0, 0.45)),
                 make_pose(_rot(rng), (0.05, 0.01 * rng.normal(), 0.47))]
        out = r.render(poses, K, extra_static=[table])
        gts, px_all = [], []
        for k, T in enumerate(poses):
            vis = out.ids == k
            alone, (u0, v0, u1, v1) = r.render_alone(k, T, K)
            px_all.append(int(alone.sum()))
            gts.append(GTInstance(k + 1, T, vis, float(vis.sum() / max(1, alone.sum())), k))
        w.add(im, Frame(out.depth, K), gts, px_count_all=px_all)
    w.close()
    (root / "test" / "000001" / "rgb").rmdir()  # depth-only dataset: the writer leaves an empty rgb/
    return root


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    return make_tiny_bop(tmp_path_factory.mktemp("tinybop"))


def _cfg(tiny: Path, **kw) -> ProfileConfig:
    # metrics in-process unless a test asks for workers (each run would spawn one otherwise)
    base = dict(dataset=str(tiny), objects=str(tiny / "models"), refiners=["none"], bop_metrics=False,
                metric_workers=0)
    base.update(kw)
    return ProfileConfig(**base)


def _rows(run, combo: str) -> list[dict]:
    return [i for r in run.records if r["type"] == "result" and r["combo"] == combo for i in r["instances"]]


def _by(summary: dict, key: str) -> dict:
    return next(c for c in summary["combinations"] if c["key"] == key)


# ----------------------------------------------------------------------------------------
def test_metrics_in_report_match_hand_computed(tiny, tmp_path):
    """GT shifted by exactly 4 mm (no rotation) or rotated by exactly 10 deg (no shift), no
    refinement: errors and every recall follow from the box diameters by hand."""
    cfg = _cfg(tiny, estimators=[StageSpec("gt-perturb", {"trans_m": 0.004}, "t4"),
                                 StageSpec("gt-perturb", {"rot_deg": 10.0}, "r10")], bop_metrics=True)
    run = run_profile(cfg, tmp_path / "out", progress=False, plots=False)
    s = run.summary
    d1, d2 = (math.sqrt(sum(x * x for x in BOX_MM[i])) / 1000 for i in (1, 2))  # 78.1 mm, 103.9 mm
    assert 0.05 * d1 < 0.004 < 0.05 * d2 and 0.02 * d2 < 0.004 < 0.1 * d1  # the cases below differ per object
    rows = _rows(run, "t4/none")
    assert len(rows) == 6 and all(r["detected"] for r in rows)
    for r in rows:  # a pure 4 mm shift moves every model point by 4 mm
        assert r["errors"]["add_m"] == pytest.approx(0.004, abs=1e-9)
        assert r["errors"]["te_m"] == pytest.approx(0.004, abs=1e-9)
        assert r["errors"]["re_deg"] == pytest.approx(0.0, abs=1e-5)
        assert r["errors"]["mssd_m"] == pytest.approx(0.004, abs=1e-9)
    a = _by(s, "t4/none")["accuracy"]
    assert a["n"] == 6
    assert a["add_s_recall"] == {"0.02": 0.0, "0.05": 0.5, "0.1": 1.0}  # only box 2 passes 0.05 d
    # VOCap AUC of six equal errors e: (0.1 - e) / 0.1 + e / (6 * 0.1)
    assert a["add_s_auc"] == pytest.approx((0.1 - 0.004) / 0.1 + 0.004 / 0.6, abs=1e-9)
    assert a["deg5cm5"] == 1.0
    # AR_MSSD: thresholds 0.05..0.5 d; box 1 fails only 0.05 d (3.9 mm < 4 mm), box 2 passes all
    assert a["bop"]["ar_mssd"] == pytest.approx((3 * 0.9 + 3 * 1.0) / 6)
    assert _by(s, "t4/none")["per_object"]["1"]["add_s_recall"]["0.05"] == 0.0
    assert _by(s, "t4/none")["per_object"]["2"]["add_s_recall"]["0.05"] == 1.0
    r10 = _rows(run, "r10/none")
    assert all(r["errors"]["re_deg"] == pytest.approx(10.0, abs=1e-6) for r in r10)
    assert all(r["errors"]["te_m"] == pytest.approx(0.0, abs=1e-12) for r in r10)
    assert _by(s, "r10/none")["accuracy"]["deg5cm5"] == 0.0
    # per_instance.csv and the BOP CSV carry the same estimates
    with open(tmp_path / "out" / "per_instance.csv") as fh:
        assert len(list(csv.DictReader(fh))) == 12
    bop = read_results_csv(s["files"]["bop_csv"]["t4/none"])
    assert len(bop) == 6
    gt = {(smp.im_id, g.obj_id): g.T_cam_obj for smp in BopDataset(tiny) for g in smp.gt}
    for b in bop:
        assert np.linalg.norm(b.t_m - gt[(b.im_id, b.obj_id)][:3, 3]) == pytest.approx(0.004, abs=1e-6)
    assert s["schema"] == "cellpose6d.profile.summary" and (s["schema_version"], s["schema_minor"]) == (2, 0)
    json.dumps(s, allow_nan=False)


def test_every_refiner_sees_the_same_hypotheses(tiny, tmp_path):
    cfg = _cfg(tiny, estimators=[StageSpec("gt-perturb", {"rot_deg": 8.0, "trans_m": 0.006}, "p")],
               refiners=["none", "icp-p2p", "icp-p2l"])
    run = run_profile(cfg, tmp_path / "out", progress=False, plots=False)
    init: dict[tuple, set] = {}
    for r in run.records:
        if r["type"] != "result":
            continue
        assert r["error"] is None
        for i in r["instances"]:
            assert i["init_hash"] == pose_hash(np.reshape(i["T_init"], (4, 4)))
            init.setdefault((r["frame"], i["gt_index"]), set()).add((r["refiner"], i["init_hash"]))
    assert len(init) == 6
    for v in init.values():
        assert {ref for ref, _ in v} == {"none", "icp-p2p", "icp-p2l"}
        assert len({h for _, h in v}) == 1  # one initial pose per instance, whatever the refiner
    # the refiners did something with it: ICP beats no refinement from the same start
    e = {k: np.median([i["errors"]["add_s_m"] for i in _rows(run, k)]) for k in ("p/none", "p/icp-p2l")}
    assert e["p/icp-p2l"] < 0.5 * e["p/none"]


def test_resume_skips_finished_frames(tiny, tmp_path, monkeypatch):
    calls: list[tuple[int, tuple]] = []
    real = engines.profile_sample

    def counting(stages, sample, index, todo=None):
        calls.append((index, tuple(todo)))
        return real(stages, sample, index, todo)

    monkeypatch.setattr(engines, "profile_sample", counting)
    out = tmp_path / "out"
    est = [StageSpec("gt-perturb", {"rot_deg": 5.0}, "p")]
    run_profile(_cfg(tiny, estimators=est, max_frames=2), out, progress=False, plots=False)
    assert [c[0] for c in calls] == select_frames(3, 2) == [0, 2]
    with open(out / "cache.jsonl", "a") as fh:
        fh.write('{"type": "result", "frame": 1, "com')  # a write torn by an interrupt
    calls.clear()
    run = run_profile(_cfg(tiny, estimators=est), out, resume=True, progress=False, plots=False)
    assert calls == [(1, ("p/none",))]
    assert run.summary["dataset"]["n_frames"] == 3 and _by(run.summary, "p/none")["accuracy"]["n"] == 6
    calls.clear()  # a refiner added on resume: only its entries are computed
    run_profile(_cfg(tiny, estimators=est, refiners=["none", "icp-p2l"]), out, resume=True, progress=False,
                plots=False)
    assert calls == [(f, ("p/icp-p2l",)) for f in (0, 1, 2)]
    calls.clear()
    run_profile(_cfg(tiny, estimators=est, refiners=["none", "icp-p2l"]), out, resume=True, progress=False,
                plots=False)
    assert calls == []
    with pytest.raises(ConfigError, match="different configuration"):
        run_profile(_cfg(tiny, estimators=est, seed=1), out, resume=True, progress=False, plots=False)


@pytest.fixture(scope="module")
def tiny_rgb_only(tiny, tmp_path_factory) -> Path:
    """The tiny dataset with its depth replaced by an RGB image (as LM-O here)."""
    import shutil

    import cv2

    root = tmp_path_factory.mktemp("tinyrgb")
    shutil.copytree(tiny, root, dirs_exist_ok=True)
    sc = root / "test" / "000001"
    (sc / "rgb").mkdir()
    for p in sorted((sc / "depth").glob("*.png")):
        d = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(sc / "rgb" / p.name), np.repeat((d > 0).astype(np.uint8)[:, :, None] * 200, 3, 2))
    shutil.rmtree(sc / "depth")
    return root


def test_skipped_combinations_are_listed_with_reasons(tiny_rgb_only, tmp_path):
    cfg = _cfg(tiny_rgb_only, estimators=["fpfh", "gt"], refiners=["none", "no-such-refiner"])
    run = run_profile(cfg, tmp_path / "out", progress=False, plots=False)
    s = run.summary
    reasons = {x["combination"]: x["reason"] for x in s["skipped"]}
    assert "unknown refiner 'no-such-refiner'" in reasons["fpfh/no-such-refiner"]
    assert "unknown refiner" in reasons["gt/no-such-refiner"]
    # fpfh needs depth: it ran on every frame and failed with a StageError, the others went on
    assert _by(s, "fpfh/none")["status"] == "failed"
    assert "StageError" in reasons["fpfh/none"] and "needs depth" in reasons["fpfh/none"]
    ok = _by(s, "gt/none")
    assert ok["status"] == "ok" and ok["accuracy"]["add_s_recall"]["0.1"] == 1.0
    assert _by(s, "fpfh/none")["accuracy"]["n"] == 6 and _by(s, "fpfh/none")["accuracy"]["n_detected"] == 0


def test_not_a_bop_folder_is_a_dataset_error(tmp_path):
    (tmp_path / "junk").mkdir()
    cfg = ProfileConfig(dataset=str(tmp_path / "junk"), objects="builtin", refiners=["none"])
    with pytest.raises(DatasetError):
        run_profile(cfg, tmp_path / "out", progress=False)


def test_config_and_helpers():
    c = Combination.parse("fpfh/icp-p2l@4")
    assert (c.estimator, c.refiner, c.iterations, c.key) == ("fpfh", "icp-p2l", 4, "fpfh/icp-p2l@4")
    assert Combination.parse("gt/none") == Combination("gt", "none")
    assert select_frames(10, 4) == [0, 3, 6, 9] and select_frames(3, None) == [0, 1, 2]
    cfg = ProfileConfig("d", "o", estimators=["fpfh"], refiners=["none", "icp-p2p"], iterations=[4, 1])
    # iterations fan out only for refiners that take a budget (ICP max_iterations)
    assert [c.key for c in cfg.combinations()] == ["fpfh/none", "fpfh/icp-p2p@1", "fpfh/icp-p2p@4"]
    with pytest.raises(ConfigError):
        ProfileConfig("d", "o", refiners=["none", "none"])
    with pytest.raises(ConfigError):
        ProfileConfig("d", "o", masks="sometimes")
    from cellpose6d.eval.report import fold_reason, pareto_front

    assert pareto_front({"a": (10.0, 0.9), "b": (5.0, 0.5), "c": (20.0, 0.8), "d": (5.0, 0.4)}) == ["b", "a"]
    assert fold_reason("icp: only 12 observed points (< 20)") == "icp: only # observed points (< #)"


def test_cli_profile_writes_report(tiny, tmp_path, capsys):
    from cellpose6d.cli import main

    out = tmp_path / "rep"
    rc = main(["profile", "--dataset", str(tiny), "--objects", str(tiny / "models"), "--estimators", "gt",
               "--refiners", "none,icp-p2l", "--iterations", "1,5", "--out", str(out), "--quiet", "--no-bop"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "| gt/icp-p2l@5 | ok | 6 |" in text
    s = json.loads((out / "summary.json").read_text())
    assert [c["key"] for c in s["combinations"]] == ["gt/none", "gt/icp-p2l@1", "gt/icp-p2l@5"]
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 5 and "Pareto" in html
    assert all(Path(p).is_file() for p in s["files"]["plots"].values())
    assert s["overhead"]["stage_s"] > 0 and 0 <= s["overhead"]["instrumentation_frac"] < 1
    # GT poses without refinement are exact; ICP from GT stays within the 0.02 d
    assert _by(s, "gt/none")["accuracy"]["add_s_recall"]["0.02"] == 1.0
    assert _by(s, "gt/icp-p2l@5")["accuracy"]["add_s_recall"]["0.02"] == 1.0
    assert main(["profile", "--dataset", str(tmp_path), "--objects", "builtin", "--out", str(out / "x")]) == 2


def test_refine_basin_study(tiny, tmp_path):
    from cellpose6d.eval.study import run_basin_study

    base = _cfg(tiny, refiners=["none", "icp-p2l"], iterations=[1, 10])
    run = run_basin_study(base, tmp_path / "basin", rot_deg=[0.0, 10.0], trans_m=[0.01], samples=2,
                          progress=False)
    st = run.summary["study"]
    assert {lv["label"] for lv in st["levels"]} == {"rot0", "rot10", "trans10mm"}
    none, icp = st["curves"]["none"], st["curves"]["icp-p2l"]
    assert icp["iterations"] == 10 and none["iterations"] is None
    by = {p["level"]: p for p in none["rot"]}
    assert by[0.0]["success"] == 1.0 and by[0.0]["n"] == 12  # 6 instances x 2 samples
    assert by[10.0]["init_err_rel_median"] == pytest.approx(by[10.0]["final_err_rel_median"])
    icp10 = {p["level"]: p for p in icp["rot"]}[10.0]
    assert icp10["final_err_rel_median"] < 0.5 * icp10["init_err_rel_median"]
    its = st["vs_iterations"]["icp-p2l"]
    assert [p["iterations"] for p in its] == [1, 10]
    assert its[1]["final_err_rel_median"] <= its[0]["final_err_rel_median"]
    files = run.summary["files"]["plots"]
    assert {"basin_success", "basin_iterations"} <= set(files) and all(Path(p).is_file() for p in files.values())


def test_ray_engine_equals_serial(tiny, tmp_path):
    pytest.importorskip("ray", reason="Ray is an optional extra (pip install 'cellpose6d[ray]')")
    cfg = _cfg(tiny, estimators=[StageSpec("gt-perturb", {"rot_deg": 8.0, "trans_m": 0.006}, "p")],
               refiners=["none", "icp-p2p"], bop_metrics=True)
    ser = run_profile(cfg, tmp_path / "serial", progress=False, plots=False)
    ray_ = run_profile(cfg, tmp_path / "ray", engine="ray", workers=2, progress=False, plots=False)

    def key(run):
        return {(r["frame"], r["combo"], i["gt_index"]): (i["init_hash"], i["T_est"], i["errors"])
                for r in run.records if r["type"] == "result" for i in r["instances"]}

    a, b = key(ser), key(ray_)
    assert len(a) == 12 and a.keys() == b.keys()
    for k in a:
        assert a[k][0] == b[k][0]
        np.testing.assert_array_equal(a[k][1], b[k][1])
        assert a[k][2] == b[k][2]
    pids = {r["pid"] for r in ray_.records if r["type"] == "frame"}
    assert len(pids) >= 1 and ray_.summary["engine"] == "ray"
    sa, sb = ser.summary["combinations"], ray_.summary["combinations"]
    assert [c["accuracy"] for c in sa] == [c["accuracy"] for c in sb]


def test_ray_engine_missing_gives_clear_error(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_ray(name, *a, **kw):
        if name == "ray" or name.startswith("ray."):
            raise ImportError("No module named 'ray'")
        return real_import(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    with pytest.raises(ConfigError, match=r"pip install 'cellpose6d\[ray\]'"):
        engines.get_engine("ray")


def test_crop_render_matches_full_renderer(tiny):
    """VSD renders: the object-frame scene with moved rays == the renderer's posed mesh, cropped."""
    st = Stages(_cfg(tiny, estimators=["gt"]))
    smp = BopDataset(tiny)[1]
    for g in smp.gt:
        m = st.library[g.obj_id]
        box = scoring._proj_box(np.asarray(m.mesh.vertices), g.T_cam_obj, K)
        crop = scoring._crop_render(st.raycast_scene(m), g.T_cam_obj, K, box)
        full = Renderer([m.mesh]).render([g.T_cam_obj], K).depth
        u0, v0, u1, v1 = box
        assert full[:v0].max() == 0 and full[v1:].max() == 0 and full[:, :u0].max() == 0 and full[:, u1:].max() == 0
        np.testing.assert_allclose(crop, full[v0:v1, u0:u1], atol=1e-5)
        assert (crop > 0).sum() > 100


def test_cropped_vsd_equals_full_image_vsd(tiny):
    """The profiler's cropped VSD == metrics.vsd_from_poses on the full image; stride 2 is close."""
    from cellpose6d.eval import metrics as M

    st1 = Stages(_cfg(tiny, estimators=["gt"]))
    st2 = Stages(_cfg(tiny, estimators=["gt"], vsd_stride=2))
    rng = np.random.default_rng(3)
    diffs = []
    for smp in BopDataset(tiny):
        for g in smp.gt:
            m = st1.library[g.obj_id]
            for rot, tr in ((3.0, 0.002), (15.0, 0.01)):
                T = perturb_pose(g.T_cam_obj, np.deg2rad(rot), tr, rng, frame="object")
                ref = M.vsd_from_poses(T[:3, :3], T[:3, 3], g.T_cam_obj[:3, :3], g.T_cam_obj[:3, 3], m.mesh,
                                       smp.frame.depth, smp.frame.intrinsics, m.diameter)
                np.testing.assert_allclose(scoring._vsd(st1, m, T, g.T_cam_obj, smp.frame, {}), ref, atol=1e-9)
                diffs.append(np.abs(np.asarray(scoring._vsd(st2, m, T, g.T_cam_obj, smp.frame, {})) - ref).max())
    assert max(diffs) < 0.05 and 0.0 < np.mean(ref) < 1.0


def test_vsd_shortcuts_equal_full_image_vsd(tiny, monkeypatch):
    """With the GT render shared across estimates (as per frame in the profiler): the estimate at
    the GT pose reuses the GT render, boxes that do not overlap give 1 without rendering, and
    every value equals metrics.vsd_from_poses on whole-image renders."""
    from cellpose6d.eval import metrics as M

    st = Stages(_cfg(tiny, estimators=["gt"]))
    renders = []
    real = scoring._crop_render
    monkeypatch.setattr(scoring, "_crop_render", lambda *a, **kw: renders.append(a[1]) or real(*a, **kw))
    rng = np.random.default_rng(5)
    smp = BopDataset(tiny)[2]
    for g in smp.gt:
        m, Tg = st.library[g.obj_id], g.T_cam_obj
        far = Tg.copy()
        far[0, 3] += 0.25  # off to the side: its box does not meet the GT box
        shared: dict = {}
        for T, n_new in ((far, 0), (Tg, 1), (perturb_pose(Tg, np.deg2rad(4.0), 0.003, rng, frame="object"), 1),
                         (perturb_pose(Tg, np.deg2rad(20.0), 0.02, rng, frame="object"), 1)):
            n0 = len(renders)
            got = scoring._vsd(st, m, T, Tg, smp.frame, shared)
            assert len(renders) - n0 == n_new  # the GT render is cast once, with the first overlapping estimate
            ref = M.vsd_from_poses(T[:3, :3], T[:3, 3], Tg[:3, :3], Tg[:3, 3], m.mesh, smp.frame.depth,
                                   smp.frame.intrinsics, m.diameter)
            np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
        assert got != [1.0] * len(M.VSD_TAUS) and scoring._vsd(st, m, far, Tg, smp.frame, shared) == [1.0] * len(M.VSD_TAUS)


def test_auto_masks_are_matched_to_gt_by_iou(tiny, tmp_path):
    """Classical segmenter: its instances are matched to GT visible masks; GT poses on them are exact."""
    run = run_profile(_cfg(tiny, estimators=["gt"], masks="auto"), tmp_path / "out", progress=False, plots=False)
    rows = _rows(run, "gt/none")
    assert len(rows) == 6
    assert all(r["detected"] for r in rows), [r["reason"] for r in rows]
    assert all(r["errors"]["add_m"] < 1e-9 for r in rows)
    # the segment stage's own figures (eval.segmentation) against the GT visible masks
    n_req = sum(g.visib_fract >= 0.3 for smp in BopDataset(tiny) for g in smp.gt)
    sg = run.summary["segmentation"]
    assert sg["n_required"] == n_req == 6 and sg["recall"] == sg["precision"] == 1.0 and sg["mean_iou"] > 0.99
    assert sg["class_accuracy"] == 0.0  # the classical segmenter names no class (the estimator does)
    assert run_profile(_cfg(tiny, estimators=["gt"]), tmp_path / "gt", progress=False,
                       plots=False).summary["segmentation"] is None  # GT masks: nothing to score


def test_identical_poses_share_errors_and_match_direct_computation(tiny):
    """The per-frame memo (errors of an estimate identical to one already scored, e.g. the
    ``none`` refiner's output = the initial pose) returns what a fresh computation gives."""
    cfg = _cfg(tiny, estimators=[StageSpec("gt-perturb", {"rot_deg": 8.0, "trans_m": 0.006}, "p")],
               bop_metrics=True)
    stages = Stages(cfg)
    sample = BopDataset(tiny)[0]
    recs = profile_sample(stages, sample, 0)
    rows = [i for r in recs if r["type"] == "result" for i in r["instances"]]
    assert rows and all(i["detected"] for i in rows)
    fresh = Stages(cfg)
    for i in rows:
        g = next(x for x in sample.gt if x.gt_index == i["gt_index"])
        model = stages.library[g.obj_id]
        direct = scoring.instance_errors(fresh, model, np.reshape(i["T_est"], (4, 4)), g.T_cam_obj, sample.frame, None, True)
        assert set(direct) == set(i["errors"])
        for k, v in direct.items():
            assert np.allclose(v, i["errors"][k], rtol=0, atol=1e-12), k
        for k in scoring.INIT_ERROR_KEYS:  # refiner 'none': the initial pose is the estimate
            assert i["init_errors"][k] == pytest.approx(i["errors"][k], abs=1e-12)
    # a memo hit is a copy: changing a returned record does not change the next one
    memo_dict: dict = {}
    g, model = sample.gt[0], stages.library[sample.gt[0].obj_id]
    a = scoring.instance_errors(stages, model, g.T_cam_obj, g.T_cam_obj, sample.frame, memo_dict, True)
    a["vsd"][0] = 99.0
    b = scoring.instance_errors(stages, model, g.T_cam_obj, g.T_cam_obj, sample.frame, memo_dict, True)
    assert b["vsd"][0] == 0.0 and len(memo_dict["errors"]) == 1


# ----------------------------------------------------------------------------------------
# metric workers: frame k's metrics in another process while the pipeline runs frame k+1
def _instances(run) -> dict[tuple, dict]:
    return {(r["frame"], r["combo"], i["gt_index"], i["sample"]): i
            for r in run.records if r["type"] == "result" for i in r["instances"]}


TIMING_COLUMNS = ("estimate_ms", "refine_ms")


def _csv_rows(path: Path) -> list[dict]:
    with open(path) as fh:
        return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in csv.DictReader(fh)]


def test_metric_worker_equals_in_process(tiny, tmp_path, monkeypatch):
    """Metrics in a worker process are exactly those computed in the pipeline's process: every
    per_instance.csv value (timings aside) and every summary accuracy, VSD included. ICP's
    parallel reductions may change a pose's last bits between any two runs, so ICP rows are
    compared where their poses are identical. Resuming with a worker computes only
    the missing frames and ends with the same file. (test_metric_worker_process compares ICP
    poses on identical tasks.)"""
    est = [StageSpec("gt-perturb", {"rot_deg": 8.0, "trans_m": 0.006, "samples": 2}, "p"), "gt"]

    def cfg(n: int, **kw) -> ProfileConfig:
        return _cfg(tiny, estimators=est, refiners=["none", "icp-p2l"], bop_metrics=True, metric_workers=n, **kw)

    runs = {n: run_profile(cfg(n), tmp_path / f"w{n}", progress=False, plots=False) for n in (0, 1)}
    a, b = (_instances(runs[n]) for n in (0, 1))
    assert a.keys() == b.keys() and len(a) == 4 * 6 + 2 * 6  # gt-perturb: 2 samples per instance
    same_pose = [k for k in a if (a[k]["T_est"], a[k]["T_init"]) == (b[k]["T_est"], b[k]["T_init"])]
    assert all(k[1].endswith("/icp-p2l") for k in a.keys() - set(same_pose)) and len(same_pose) > len(a) / 2
    for k in same_pose:
        assert a[k]["detected"] and a[k]["errors"]["vsd"] is not None
        assert (a[k]["errors"], a[k]["init_errors"]) == (b[k]["errors"], b[k]["init_errors"]), k
    rows0, rows1 = (_csv_rows(tmp_path / f"w{n}" / "per_instance.csv") for n in (0, 1))
    assert [r for r in rows0 if r["refiner"] == "none"] == [r for r in rows1 if r["refiner"] == "none"]
    for c0, c1 in zip(runs[0].summary["combinations"], runs[1].summary["combinations"]):
        if c0["refiner"] == "none":
            assert [c0[x] for x in ("accuracy", "accuracy_all", "by_visib")] == \
                   [c1[x] for x in ("accuracy", "accuracy_all", "by_visib")]
    ov0, ov1 = runs[0].summary["overhead"], runs[1].summary["overhead"]
    assert (ov0["metric_workers"], ov0["metrics_wait_s"], ov1["metric_workers"]) == (0, 0.0, 1)
    assert ov1["metrics_wait_s"] >= 0 and ov1["metrics_s"] > 0 and 0 < ov1["overhead_frac"] < 1
    frames1 = [r for r in runs[1].records if r["type"] == "frame"]
    assert all(r["metrics_in_worker"] and r["metrics_ms"] > 0 for r in frames1)
    assert not any(r["metrics_in_worker"] for r in runs[0].records if r["type"] == "frame")

    calls: list[int] = []
    real = engines.pipeline_sample
    monkeypatch.setattr(engines, "pipeline_sample",
                        lambda st, smp, i, todo=None: calls.append(i) or real(st, smp, i, todo))
    out = tmp_path / "resumed"
    run_profile(cfg(1, max_frames=2), out, progress=False, plots=False)
    with open(out / "cache.jsonl", "a") as fh:
        fh.write('{"type": "result", "frame": 1, "com')  # a write torn by an interrupt
    calls.clear()
    resumed = run_profile(cfg(1), out, resume=True, progress=False, plots=False)
    assert calls == [1] and resumed.summary["dataset"]["n_frames"] == 3
    r = _instances(resumed)
    assert r.keys() == a.keys()
    assert all(r[k]["errors"] == a[k]["errors"] for k in same_pose
               if (r[k]["T_est"], r[k]["T_init"]) == (a[k]["T_est"], a[k]["T_init"]))
    none_rows = [x for x in _csv_rows(out / "per_instance.csv") if x["refiner"] == "none"]
    assert none_rows == [x for x in rows0 if x["refiner"] == "none"]


def test_metric_worker_process(tiny):
    """The worker is niced, single-threaded, leaves this process's environment alone, and
    scores a frame's task (ICP poses and VSD included) exactly as this process does."""
    import os

    cfg = _cfg(tiny, estimators=[StageSpec("gt-perturb", {"rot_deg": 8.0, "trans_m": 0.006}, "p")],
               refiners=["none", "icp-p2l"], bop_metrics=True)
    env_before = dict(os.environ)
    pool = engines.start_metric_pool(cfg, 1)
    try:
        assert dict(os.environ) == env_before
        assert pool.submit(os.nice, 0).result() == min(19, os.nice(0) + engines.WORKER_NICE)  # 19: the cap
        assert all(pool.submit(os.getenv, k).result() == "1" for k in engines.WORKER_ENV)
        stages = Stages(cfg)
        for smp_index, smp in enumerate(BopDataset(tiny)):
            task = pipeline_sample(stages, smp, smp_index).task
            # 2 instances x 2 refiners, and each estimate against the BOP target of its object
            assert [j.bop_only for j in task.jobs].count(False) == 4 == [j.bop_only for j in task.jobs].count(True)
            assert task.depth is not None
            here, _ = scoring.score_task(stages, task)
            there, _ = pool.submit(engines._score_in_worker, task).result()
            assert there == here and all(x["errors"]["vsd"] is not None for x in here)
    finally:
        pool.shutdown()


def test_metric_worker_options(tiny, monkeypatch):
    import argparse

    from cellpose6d.eval.cli import add_arguments, config_from_args

    cfg = _cfg(tiny, metric_workers=None)
    monkeypatch.setattr(engines.os, "sched_getaffinity", lambda pid: {0, 1})
    assert engines.metric_worker_count(cfg) == 1  # a CPU left over by the pipeline's one thread
    assert engines.metric_worker_count(_cfg(tiny, metric_workers=None, num_threads=2)) == 0
    assert engines.metric_worker_count(_cfg(tiny, metric_workers=3)) == 3
    with pytest.raises(ConfigError, match="metric_workers"):
        _cfg(tiny, metric_workers=-1)
    assert cfg.fingerprint() == _cfg(tiny, metric_workers=1).fingerprint()  # a resume may change it
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--dataset", str(tiny), "--out", "x", "--metric-workers", "0"])
    assert config_from_args(args).metric_workers == 0
    assert config_from_args(parser.parse_args(["--dataset", str(tiny), "--out", "x"])).metric_workers is None


def test_frames_get_the_pipelines_checks(tiny, tmp_path):
    """A cell whose camera is not the dataset's: Pipeline.run refuses such frames, and so does
    the profiler (before segmenting), naming the check."""
    import yaml

    from cellpose6d.cell import default_cell

    other = CameraIntrinsics(400.0, 400.0, 80.0, 60.0, W, H)  # fx 400 instead of 300
    cell = tmp_path / "cell.yaml"
    cell.write_text(yaml.safe_dump(default_cell().with_camera(other, None).to_dict()))
    s = run_profile(_cfg(tiny, estimators=["gt"], cell=str(cell)), tmp_path / "out", progress=False,
                    plots=False).summary
    assert _by(s, "gt/none")["status"] == "failed"
    reason = next(x["reason"] for x in s["skipped"] if x["combination"] == "gt/none")
    assert "prepare: IntrinsicsError" in reason

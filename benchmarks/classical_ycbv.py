"""Classical pose estimation on real frames: Open3D's tutorial pipeline beside the project's
``fpfh`` estimator + refiner run through the real Pipeline stages, with ground-truth masks.

(a) ``tutorial``: Open3D's global-registration tutorial written from its documentation: the
    model sampled to points (source), the masked back-projected depth (target), both voxel
    down-sampled at ``--tutorial-voxel-frac`` x the object diameter, normals (radius 2 voxels),
    FPFH (radius 5 voxels), ``registration_ransac_based_on_feature_matching`` (mutual filter,
    1.5-voxel distance, edge-length 0.9 + distance checkers, 100000 iterations, 0.999), then
    point-to-plane ``registration_icp`` at 0.4 voxel on the full-resolution clouds.
(b) ``project``: ``Pipeline`` with the ``gt`` segmenter, the ``fpfh`` estimator (``--fpfh``
    parameters), ``--refiner``, the depth verifier choosing per instance; collision and grasps
    off. Each stage (estimate, refine, verify) is timed on its own.

Metrics (cellpose6d.eval.metrics): ADD(-S)@0.1d with ADD-S for the library's ADD-S objects
(``adds_symmetric_obj_ids.json`` of a BOP models folder), ADD(S) AUC and ADD-S AUC (VOCap,
0.1 m), per object. For the project row also the ROC of the depth-verification score with
"correct" = ADD(-S) < 0.1 d, for the chosen pose per instance and for every refined
hypothesis; the curve is written as PNG next to the JSON.

    python benchmarks/classical_ycbv.py [--data DATASET_DIR] [--max-frames 40] [--min-visib 0.3]
        [--rows tutorial,project] [--fpfh '{"hypotheses": 1}'] [--refiner icp-p2l]
        [--json out/classical_ycbv.json]

``--synth N --seed S``: N generated bin-scene frames of the built-in parts instead (the same
rows), to check that a change for real frames keeps the generated-scene accuracy.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import open3d as o3d
import trimesh
from tqdm import tqdm

from cellpose6d import Pipeline
from cellpose6d.config import CollisionConfig, GraspConfig, PipelineConfig, StageConfig
from cellpose6d.data.bop import gt_instances
from cellpose6d.eval.metrics import add_or_adds, adds, auc, recall_at
from cellpose6d.geometry.clouds import open3d_threads
from cellpose6d.geometry.transforms import backproject
from cellpose6d.objects.library import load_library
from cellpose6d.verify import calibrate as vcal
from cellpose6d.verify.depth import DepthVerifier

from _data import YCBV as DEFAULT_DATA  # noqa: E402
_reg = o3d.pipelines.registration
THRESHOLDS = (0.5, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85, 0.9)


# -- (a) Open3D's tutorial pipeline ------------------------------------------------------------
class TutorialPipeline:
    """Open3D's "Global registration" tutorial (model -> scene) per instance; model clouds
    cached per object. ``threads=1`` and a seed per RANSAC keep it bitwise repeatable."""

    def __init__(self, voxel_frac: float = 0.05, model_points: int = 20000, seed: int = 0) -> None:
        self.voxel_frac, self.model_points, self.seed = voxel_frac, model_points, seed
        self._models: dict[str, tuple] = {}

    @staticmethod
    def _preprocess(pcd: o3d.geometry.PointCloud, voxel: float):
        down = pcd.voxel_down_sample(voxel)
        down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
        fpfh = _reg.compute_fpfh_feature(down, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
        return down, fpfh

    def _model(self, model, voxel: float):
        if model.name not in self._models:
            pts, _ = trimesh.sample.sample_surface(model.mesh, self.model_points, seed=self.seed)
            full = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(pts, dtype=np.float64)))
            with open3d_threads(1, seed=self.seed):
                full.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
                self._models[model.name] = (full, *self._preprocess(full, voxel))
        return self._models[model.name]

    def pose(self, scene_pts: np.ndarray, model) -> tuple[np.ndarray, dict[str, float]]:
        """(T_cam_obj 4x4, CPU ms of features / ransac / icp) for (N, 3) observed points (m)."""
        voxel = self.voxel_frac * model.diameter
        c0 = time.process_time()
        src_full, src, src_f = self._model(model, voxel)
        tgt_full = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scene_pts))
        with open3d_threads(1, seed=self.seed):
            tgt_full.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
            tgt, tgt_f = self._preprocess(tgt_full, voxel)
        c1 = time.process_time()
        dist = 1.5 * voxel
        with open3d_threads(1, seed=self.seed):
            ransac = _reg.registration_ransac_based_on_feature_matching(
                src, tgt, src_f, tgt_f, True, dist, _reg.TransformationEstimationPointToPoint(False), 3,
                [_reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), _reg.CorrespondenceCheckerBasedOnDistance(dist)],
                _reg.RANSACConvergenceCriteria(100000, 0.999))
        c2 = time.process_time()
        with open3d_threads(1):
            icp = _reg.registration_icp(src_full, tgt_full, 0.4 * voxel, ransac.transformation,
                                        _reg.TransformationEstimationPointToPlane())
        c3 = time.process_time()
        return (np.asarray(icp.transformation, dtype=np.float64),
                {"features": (c1 - c0) * 1e3, "ransac": (c2 - c1) * 1e3, "icp": (c3 - c2) * 1e3})


# -- metrics ---------------------------------------------------------------------------------
def errors(T: np.ndarray, Tg: np.ndarray, m) -> tuple[float, float]:
    """(ADD(-S) error, ADD-S error) in metres of estimate T against GT Tg for model m."""
    e = add_or_adds(T[:3, :3], T[:3, 3], Tg[:3, :3], Tg[:3, 3], m.points, m.adds_symmetric)
    s = adds(T[:3, :3], T[:3, 3], Tg[:3, :3], Tg[:3, 3], m.points)
    return float(e), float(s)


def summary(rec: dict, lib) -> dict:
    e, s, d, o = (np.asarray(rec[k]) for k in ("e", "s", "d", "obj"))
    out = {"n": int(len(e)), "add(s)_0.1d": 100 * recall_at(e, d), "add(s)_auc": 100 * auc(e),
           "adds_auc": 100 * auc(s), "per_object": {}}
    for n in sorted(set(o.tolist())):
        sel = o == n
        out["per_object"][n] = {"n": int(sel.sum()), "metric": "ADD-S" if lib[n].adds_symmetric else "ADD",
                                "add(s)_0.1d": 100 * recall_at(e[sel], d[sel]), "add(s)_auc": 100 * auc(e[sel])}
    if "any_ok" in rec:
        out["some_hypothesis_correct"] = 100 * float(np.mean(rec["any_ok"]))
    out["cpu_ms_per_part"] = {k: {"median": float(np.median(v)), "p95": float(np.percentile(v, 95))}
                              for k, v in rec["ms"].items()}
    return out


def roc(scores: list[float], correct: list[bool]) -> dict:
    """ROC of a score separating correct (True) from wrong: AUC (probability that a correct
    pose outscores a wrong one, ties half) and TPR / FPR at fixed thresholds."""
    s, c = np.asarray(scores, dtype=np.float64), np.asarray(correct, dtype=bool)
    auc_roc = vcal.roc_auc(s, c) if c.any() and not c.all() else float("nan")
    rows = [dict(zip(("threshold", "tpr", "fpr"), (t, *vcal.rates_at(s, c, t)))) for t in THRESHOLDS]
    def num(x: float) -> float | None:  # JSON has no NaN: undefined (no correct / no wrong poses) is null
        return None if np.isnan(x) else x

    rows = [{k: num(v) for k, v in r.items()} for r in rows]
    return {"n_correct": int(c.sum()), "n_wrong": int((~c).sum()), "auc": num(auc_roc), "at": rows,
            "_s": s.tolist(), "_c": c.tolist()}


def roc_png(rocs: dict[str, dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    for lbl, r in rocs.items():
        s, c = np.asarray(r["_s"]), np.asarray(r["_c"], dtype=bool)
        if c.all() or not c.any():
            continue
        _, tpr, fpr = vcal.roc_curve(s, c)
        ax.plot(fpr, tpr, label=f"{lbl} (AUC {_f(r['auc'], 3)})")
    ax.plot([0, 1], [0, 1], "k:", lw=0.8)
    ax.set_xlabel("false-positive rate (wrong poses accepted)")
    ax.set_ylabel("true-positive rate (correct poses accepted)")
    ax.set_title("verification ROC: correct = ADD(-S) (or ADD-S) < 0.1 d", fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _f(x: float | None, digits: int = 2) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def _add(v: tuple[list, list, list], score: float, e: float, s: float, diameter: float) -> None:
    v[0].append(score), v[1].append(e < 0.1 * diameter), v[2].append(s < 0.1 * diameter)


# -- main ----------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="BOP dataset dir with models/ and test/")
    ap.add_argument("--max-frames", type=int, default=40, help="0 = all")
    ap.add_argument("--min-visib", type=float, default=0.3)
    ap.add_argument("--rows", default="tutorial,project")
    ap.add_argument("--tutorial-voxel-frac", type=float, default=0.05)
    ap.add_argument("--fpfh", default="{}", help="fpfh estimator parameters (JSON)")
    ap.add_argument("--refiner", default="icp-p2l")
    ap.add_argument("--refiner-params", default="{}", help="refiner parameters (JSON)")
    ap.add_argument("--set", default=None, help="further PipelineConfig fields of the project row (JSON)")
    ap.add_argument("--synth", type=int, default=0, help="N generated frames of the built-in parts instead")
    ap.add_argument("--seed", type=int, default=777, help="--synth scene seed")
    ap.add_argument("--json", type=Path, default=Path("out/classical_ycbv.json"))
    a = ap.parse_args(argv)
    print("command: python benchmarks/classical_ycbv.py " + " ".join(argv if argv is not None else sys.argv[1:]))
    rows = [r for r in a.rows.split(",") if r]

    if a.synth:
        from cellpose6d.data.synth.generator import iter_synth_frames

        lib = load_library("builtin", with_grasps=False)
        samples = list(iter_synth_frames(lib, a.synth, seed=a.seed))
    else:
        if not (a.data / "models").is_dir():
            print(f"no BOP dataset at {a.data}; nothing to do")
            return 0
        from cellpose6d.data.bop import BopDataset

        lib = load_library(str(a.data / "models"), with_grasps=False)
        ds = BopDataset(a.data / "test", load_rgb=False)
        n = len(ds) if not a.max_frames else min(a.max_frames, len(ds))
        samples = (ds[i] for i in range(n))

    fpfh_kw = json.loads(a.fpfh)
    cfg = PipelineConfig(segmenter=StageConfig("gt"), estimator=StageConfig("fpfh", fpfh_kw),
                         refiner=StageConfig(a.refiner, json.loads(a.refiner_params)),
                         fallback_estimator=None, fallback_max_violation=None,
                         collision=CollisionConfig(enabled=False), grasps=GraspConfig(enabled=False), num_threads=1)
    if a.set:  # e.g. the second opinion: {"fallback_estimator": "fpfh", "fallback_max_violation": 0.3, ...}
        cfg = cfg.replace(**json.loads(a.set))
    pipe = Pipeline(lib, None, cfg)
    verifier = pipe.verifier if pipe.verifier is not None else DepthVerifier()
    tut = TutorialPipeline(a.tutorial_voxel_frac)
    rec = {r: {"e": [], "s": [], "d": [], "obj": [], "ms": {}} for r in rows}
    # score, ADD(-S) correct, ADD-S correct (what depth alone can see: surfaces in place)
    ver = {"chosen": ([], [], []), "all hypotheses": ([], [], []), "tutorial": ([], [], [])}
    n_frames = 0
    for smp in tqdm(samples, desc="frames", total=a.synth or a.max_frames or None):
        insts, gts = gt_instances(smp, lib, a.min_visib)
        if not insts:
            continue
        n_frames += 1
        frame = smp.frame
        if "tutorial" in rows:
            r = rec["tutorial"]
            for inst, g in zip(insts, gts):
                m = lib[g.obj_id]
                T, ms = tut.pose(backproject(frame.depth, frame.intrinsics, inst.mask), m)
                e, s = errors(T, g.T_cam_obj, m)
                r["e"].append(e), r["s"].append(s), r["d"].append(m.diameter), r["obj"].append(m.name)
                for k, v in ms.items():
                    r["ms"].setdefault(k, []).append(v)
                vs = verifier.score_pose(frame.depth, frame.intrinsics, m, T, inst.mask)
                _add(ver["tutorial"], vs.score, e, s, m.diameter)
        if "project" in rows:
            r = rec["project"]
            cpu = {}
            c = time.process_time()
            seg = pipe.segment(frame, insts)
            cpu["segment"], c = time.process_time() - c, time.process_time()
            hyps = pipe.estimate(frame, seg)
            cpu["estimate"], c = time.process_time() - c, time.process_time()
            hyps = pipe.refine(frame, seg, hyps)
            cpu["refine"], c = time.process_time() - c, time.process_time()
            chosen = pipe.verify_and_choose(frame, seg, hyps)
            cpu["verify"] = time.process_time() - c
            for k, v in cpu.items():
                r["ms"].setdefault(k, []).append(v * 1e3 / len(seg))
            r["ms"].setdefault("hypotheses", []).append(len(hyps) / len(seg))
            by_id = {inst.instance_id: g for inst, g in zip(insts, gts)}
            got = {h.instance_id: (h, vs) for h, vs in chosen}
            for inst in insts:
                g, m = by_id[inst.instance_id], lib[by_id[inst.instance_id].obj_id]
                if inst.instance_id in got:
                    h, vs = got[inst.instance_id]
                    e, s = errors(h.T_cam_obj, g.T_cam_obj, m)
                    _add(ver["chosen"], vs.score, e, s, m.diameter)
                else:  # dropped by the segmenter (too little depth): a miss
                    e = s = float("inf")
                r["e"].append(e), r["s"].append(s), r["d"].append(m.diameter), r["obj"].append(m.name)
            # Every refined hypothesis: its verification (for the ROC) and whether any of an
            # instance's hypotheses is correct (what a perfect chooser would reach).
            all_scores = pipe.verifier.verify(frame, seg, hyps, lib) if pipe.verifier is not None else []
            any_ok = {inst.instance_id: False for inst in insts}
            for k, h in enumerate(hyps):
                g, m = by_id[h.instance_id], lib[by_id[h.instance_id].obj_id]
                e, s = errors(h.T_cam_obj, g.T_cam_obj, m)
                any_ok[h.instance_id] |= bool(e < 0.1 * m.diameter)
                if all_scores and len(hyps) > len(chosen):
                    _add(ver["all hypotheses"], all_scores[k].score, e, s, m.diameter)
            r.setdefault("any_ok", []).extend(any_ok[inst.instance_id] for inst in insts)

    src = (f"generated frames (seed {a.seed}), built-in parts" if a.synth
           else os.path.relpath(a.data, Path(__file__).resolve().parents[1]))
    out = {"command": "python benchmarks/classical_ycbv.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "data": src, "frames": n_frames, "min_visib": a.min_visib, "fpfh": fpfh_kw, "refiner": a.refiner,
           "rows": {k: summary(v, lib) for k, v in rec.items() if v["e"]},
           "verify_roc": {k: roc(v[0], v[1]) for k, v in ver.items() if v[0]},
           "verify_roc_adds": {k: roc(v[0], v[2]) for k, v in ver.items() if v[0]}}
    print(f"\n{src}: {n_frames} frames, GT masks, visib_fract >= {a.min_visib}; project = fpfh {fpfh_kw or '(defaults)'} "
          f"+ {a.refiner}, depth verifier picks per instance")
    print(f"{'row':<10} {'n':>4} {'ADD(-S)@0.1d':>12} {'ADD(S) AUC':>10} {'ADD-S AUC':>9}   CPU ms per part, median (p95)")
    for k, v in out["rows"].items():
        ms = ", ".join(f"{p} {t['median']:.0f} ({t['p95']:.0f})" for p, t in v["cpu_ms_per_part"].items()
                       if p != "hypotheses")
        hy = v["cpu_ms_per_part"].get("hypotheses")
        print(f"{k:<10} {v['n']:4d} {v['add(s)_0.1d']:12.1f} {v['add(s)_auc']:10.1f} {v['adds_auc']:9.1f}   {ms}"
              + (f"; {hy['median']:.1f} hypotheses/part, one of them correct for {v['some_hypothesis_correct']:.1f} %"
                 if hy else ""))
    names = sorted({n for v in out["rows"].values() for n in v["per_object"]})
    print("per object ADD(-S)@0.1d: " + " / ".join(out["rows"]))
    for n in names:
        cells = [f"{v['per_object'][n]['add(s)_0.1d']:5.1f}" if n in v["per_object"] else "    -"
                 for v in out["rows"].values()]
        po = next(v["per_object"][n] for v in out["rows"].values() if n in v["per_object"])
        print(f"  {n:<16} {po['metric']:<5} n={po['n']:<3d} " + "  ".join(cells))
    for key, what in (("verify_roc", "ADD(-S)"), ("verify_roc_adds", "ADD-S")):
        print(f"depth-verification score ROC (correct = {what} < 0.1 d):")
        for k, v in out[key].items():
            at = "  ".join(f">={t['threshold']:.2f}: TPR {_f(t['tpr'])} FPR {_f(t['fpr'])}" for t in v["at"][1::2])
            print(f"  {k:<15} correct {v['n_correct']:3d} wrong {v['n_wrong']:3d} AUC {_f(v['auc'], 3)}   {at}")
    a.json.parent.mkdir(parents=True, exist_ok=True)
    png = a.json.with_suffix(".roc.png")
    roc_png({**out["verify_roc"], **{f"{k}, ADD-S": v for k, v in out["verify_roc_adds"].items()}}, png)
    for v in [*out["verify_roc"].values(), *out["verify_roc_adds"].values()]:
        v.pop("_s"), v.pop("_c")
    a.json.write_text(json.dumps(out, indent=1))
    print(f"wrote {a.json} and {png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

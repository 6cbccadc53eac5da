"""Score a BOP results CSV against a BOP dataset's ground truth: ADD(-S)@0.1d, ADD(S) AUC and
ADD-S AUC (VOCap, 0.1 m), overall and per object, the metrics of benchmarks/classical_ycbv.py.

Scored: every GT instance of an object in the library with ``visib_fract >= --min-visib``. Each
is matched to the estimate of the same image and object with the smallest ADD(-S) error (one
estimate per instance; with GT masks the pipeline emits one per given instance); an instance
without an estimate counts as a miss (infinite error). ADD-S is used for the objects of the
models folder's ``adds_symmetric_obj_ids.json``, ADD otherwise.

    python benchmarks/score_results.py OUT/results.csv --dataset DATASET_DIR [--objects MODELS_DIR]
        [--min-visib 0.3] [--max-frames N] [--json OUT/scores.json]
"""
from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cellpose6d.data.bop import BopDataset, read_results_csv
from cellpose6d.eval.metrics import add_or_adds, adds, auc, recall_at
from cellpose6d.objects.library import load_library


def score(results_csv: str | Path, dataset: str | Path, objects: str | Path | None = None,
          min_visib: float = 0.3, max_frames: int | None = None, progress: bool = True) -> dict:
    """Figures (percent) of ``results_csv`` on ``dataset`` (its first ``max_frames`` images, the
    order ``cellpose6d predict`` runs them in); ``objects`` defaults to DATASET/models."""
    lib = load_library(str(objects or Path(dataset) / "models"), with_grasps=False)
    est: dict[tuple[int, int, int], list[np.ndarray]] = defaultdict(list)
    for r in read_results_csv(results_csv):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = r.R, r.t_m
        est[(int(r.scene_id), int(r.im_id), int(r.obj_id))].append(T)
    ds = BopDataset(dataset, load_rgb=False, load_masks=False)
    n_frames = len(ds) if max_frames is None else min(len(ds), max_frames)
    e_all, s_all, d_all, names = [], [], [], []
    for i in tqdm(range(n_frames), desc="score", unit="frame", disable=not progress):
        smp = ds[i]
        used: set[tuple[tuple[int, int, int], int]] = set()
        for g in smp.gt:
            vf = g.visib_fract if np.isfinite(g.visib_fract) else 1.0
            if g.obj_id not in lib or vf < min_visib:
                continue
            m = lib[g.obj_id]
            key = (smp.scene_id, smp.im_id, g.obj_id)
            Rg, tg = g.T_cam_obj[:3, :3], g.T_cam_obj[:3, 3]
            best = (np.inf, np.inf, -1)
            for k, T in enumerate(est.get(key, [])):
                if (key, k) in used:
                    continue
                e = float(add_or_adds(T[:3, :3], T[:3, 3], Rg, tg, m.points, m.adds_symmetric))
                if e < best[0]:
                    best = (e, float(adds(T[:3, :3], T[:3, 3], Rg, tg, m.points)), k)
            if best[2] >= 0:
                used.add((key, best[2]))
            e_all.append(best[0]), s_all.append(best[1]), d_all.append(m.diameter), names.append(m.name)
    e, s, d, o = (np.asarray(x) for x in (e_all, s_all, d_all, names))
    out = {"results": str(results_csv), "dataset": str(dataset), "min_visib": min_visib, "n_frames": n_frames,
           "n": int(len(e)),
           "n_missing": int(np.isinf(e).sum()), "add(s)_0.1d": 100 * recall_at(e, d), "add(s)_auc": 100 * auc(e),
           "adds_auc": 100 * auc(s), "per_object": {}}
    for n in sorted(set(o.tolist())):
        sel = o == n
        out["per_object"][n] = {"n": int(sel.sum()), "metric": "ADD-S" if lib[n].adds_symmetric else "ADD",
                                "add(s)_0.1d": 100 * recall_at(e[sel], d[sel]), "add(s)_auc": 100 * auc(e[sel]),
                                "adds_auc": 100 * auc(s[sel])}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("results", help="BOP results CSV (scene_id,im_id,obj_id,score,R,t,time)")
    ap.add_argument("--dataset", required=True, help="BOP dataset dir (or split / scene dir) with ground truth")
    ap.add_argument("--objects", default=None, help="object library (default: DATASET/models)")
    ap.add_argument("--min-visib", type=float, default=0.3)
    ap.add_argument("--max-frames", type=int, default=None, help="score only the first N images (as predicted)")
    ap.add_argument("--json", default=None, help="write the figures here")
    args = ap.parse_args(argv)
    out = score(args.results, args.dataset, args.objects, args.min_visib, args.max_frames)
    print(f"{out['n']} instances ({out['n_missing']} without an estimate): ADD(-S)@0.1d {out['add(s)_0.1d']:.1f} %, "
          f"ADD(S) AUC {out['add(s)_auc']:.1f}, ADD-S AUC {out['adds_auc']:.1f}")
    for n, v in out["per_object"].items():
        print(f"  {n:<28} n {v['n']:3d}  {v['metric']:<5} @0.1d {v['add(s)_0.1d']:5.1f}  AUC {v['add(s)_auc']:5.1f}"
              f"  ADD-S AUC {v['adds_auc']:5.1f}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""FPFH + each refiner on real YCB-Video frames (or generated bin scenes) with ground-truth masks.

For every annotated instance (visib_fract >= --min-visib) of ``../shared/data/ycbv/test``:
the GT mask (through GivenMasksSegmenter, optionally eroded) gives the observed points, the
FPFH estimator the initial pose (object known), and each refiner refines it. Also each refiner
started from the ground-truth pose (the accuracy the sensor allows). Prints ADD(-S) recall at
0.1 d (ADD-S for the objects in adds_symmetric_obj_ids.json), ADD-S AUC and ms per part.

    .venv/bin/python benchmarks/refiners_ycbv.py [--max-frames 40] [--erode 0]
        [--refiners none,icp-p2p,icp-p2l,icp-multiscale,kiss] [--cache out/fpfh_init.npz]
        [--fpfh '{"voxel_frac": 0.05}'] [--params '{"icp-p2l": {"kernel": "tukey"}}']

``--synth N --seed S`` runs on N generated bin-scene frames of the built-in parts instead
(cellpose6d.data.synth, default noise), with the built-in library.

``--cache`` stores the FPFH initial poses so refiner variants can be compared without
re-running RANSAC (the cache key includes the FPFH parameters and the erosion).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cellpose6d import registry
from cellpose6d.data.bop import BopDataset
from cellpose6d.estimate.fpfh import FPFHRansacEstimator
from cellpose6d.eval.metrics import add_or_adds, adds, auc, recall_at
from cellpose6d.objects.library import load_bop_models
from cellpose6d.segment.masks import GivenMasksSegmenter
from cellpose6d.types import Hypothesis

from _data import YCBV as DEFAULT_DATA  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--max-frames", type=int, default=0, help="0 = all")
    ap.add_argument("--frame-step", type=int, default=1)
    ap.add_argument("--min-visib", type=float, default=0.3)
    ap.add_argument("--erode", type=int, default=0, help="GT mask erosion (px)")
    ap.add_argument("--refiners", default="none,icp-p2p,icp-p2l,icp-multiscale,kiss")
    ap.add_argument("--fpfh", default="{}", help="FPFH parameters (JSON)")
    ap.add_argument("--params", default="{}", help="refiner name -> parameters (JSON)")
    ap.add_argument("--variants", default="{}", help="extra rows: label -> [registry name, params] (JSON)")
    ap.add_argument("--cache", type=Path, default=None)
    ap.add_argument("--no-gt-init", action="store_true")
    ap.add_argument("--per-object", action="store_true")
    ap.add_argument("--synth", type=int, default=0, help="N generated frames of the built-in parts instead")
    ap.add_argument("--seed", type=int, default=2024, help="--synth scene seed")
    a = ap.parse_args(argv)
    if not a.synth and not a.data.is_dir():
        print(f"no data at {a.data}; nothing to do")
        return 0
    print("command:", " ".join([Path(sys.argv[0]).name] + (argv if argv is not None else sys.argv[1:])))

    if a.synth:
        from cellpose6d.data.synth.generator import iter_synth_frames
        from cellpose6d.objects.library import load_builtin

        lib = load_builtin(with_grasps=False)
        ds = list(iter_synth_frames(lib, a.synth, seed=a.seed))
    else:
        lib = load_bop_models(a.data / "models")
        ds = BopDataset(a.data / "test", load_rgb=False)
    seg = GivenMasksSegmenter(erode_px=a.erode, source="gt")
    fpfh_kw = json.loads(a.fpfh)
    est = FPFHRansacEstimator(**fpfh_kw)
    params = json.loads(a.params)
    rows: list[tuple[str, str, dict]] = [(n, n, params.get(n, {})) for n in a.refiners.split(",") if n]
    rows += [(lbl, v[0], v[1]) for lbl, v in json.loads(a.variants).items()]
    refiners = {lbl: registry.create("refiner", name, **kw) for lbl, name, kw in rows}

    idx = list(range(0, len(ds), a.frame_step))
    if a.max_frames:
        idx = idx[: a.max_frames]
    key = hashlib.sha1(json.dumps([fpfh_kw, a.erode, a.min_visib, idx, a.synth, a.seed]).encode()).hexdigest()[:12]
    cached = None
    if a.cache is not None and a.cache.is_file():
        z = np.load(a.cache, allow_pickle=False)
        if str(z["key"]) == key:
            cached = {"T": z["T"], "ms": z["ms"]}
    inits, fpfh_ms = [], []

    res: dict[str, dict[str, list]] = {lbl: {"e": [], "e_gt": [], "s_gt": [], "s": [], "ms": [], "cpu": [], "it": []}
                                       for lbl in refiners}
    e_init, s_init, diam, oids = [], [], [], []
    k = 0
    for i in tqdm(idx, desc="ycbv frames"):
        smp = ds[i]
        gts = [g for g in smp.gt if g.mask_visib is not None and g.visib_fract >= a.min_visib]
        insts = seg.segment(smp.frame, lib, given=gts)
        by_gt = {g.gt_index: g for g in gts}
        for inst in insts:
            g = by_gt[inst.instance_id]
            m = lib[g.obj_id]
            if cached is not None:
                T0, ms = cached["T"][k], float(cached["ms"][k])
            else:
                c0 = time.process_time()
                T0 = est.estimate(smp.frame, [inst], lib)[0].T_cam_obj
                ms = (time.process_time() - c0) * 1e3
            k += 1
            inits.append(T0)
            fpfh_ms.append(ms)
            Tg = g.T_cam_obj
            e_init.append(add_or_adds(T0[:3, :3], T0[:3, 3], Tg[:3, :3], Tg[:3, 3], m.points, m.adds_symmetric))
            s_init.append(adds(T0[:3, :3], T0[:3, 3], Tg[:3, :3], Tg[:3, 3], m.points))
            diam.append(m.diameter)
            oids.append(g.obj_id)
            for lbl, r in refiners.items():
                for start, ek, sk in ((T0, "e", "s"), (Tg, "e_gt", "s_gt")):
                    if start is Tg and a.no_gt_init:
                        continue
                    h = Hypothesis(obj_id=m.name, T_cam_obj=start, score=1.0, instance_id=inst.instance_id)
                    t0, c0 = time.perf_counter(), time.process_time()
                    hr = r.refine(smp.frame, [inst], [h], lib)[0]
                    ms_r = (time.perf_counter() - t0) * 1e3
                    cpu_r = (time.process_time() - c0) * 1e3
                    T = hr.T_cam_obj
                    res[lbl][ek].append(add_or_adds(T[:3, :3], T[:3, 3], Tg[:3, :3], Tg[:3, 3], m.points,
                                                    m.adds_symmetric))
                    res[lbl][sk].append(adds(T[:3, :3], T[:3, 3], Tg[:3, :3], Tg[:3, 3], m.points))
                    if start is T0:
                        res[lbl]["ms"].append(ms_r)
                        res[lbl]["cpu"].append(cpu_r)
                        res[lbl]["it"].append(hr.fit.iterations if hr.fit else 0)
    if a.cache is not None and cached is None:
        np.savez(a.cache, key=key, T=np.array(inits), ms=np.array(fpfh_ms))

    d = np.array(diam)
    src = f"generated frames (seed {a.seed}), built-in parts" if a.synth else f"{a.data}"
    print(f"\n{src}: {len(d)} instances (visib_fract >= {a.min_visib}) in {len(idx)} frames; GT masks eroded {a.erode} px; "
          f"FPFH params {fpfh_kw or 'defaults'}")
    print(f"FPFH alone: ADD(-S)@0.1d {100 * recall_at(e_init, d):.1f} %, ADD-S AUC {100 * auc(s_init):.1f}, "
          f"{np.median(fpfh_ms):.0f} ms CPU/part median (p95 {np.percentile(fpfh_ms, 95):.0f})"
          + (" [cached]" if cached is not None else ""))
    print(f"{'refiner':<22} {'ADD(-S)@0.1d':>12} {'ADD-S@0.1d':>10} {'ADD-S AUC':>9} {'from GT':>8} {'AUC GT':>7} "
          f"{'wall ms med':>11} {'p95':>6} {'CPU ms med':>10} {'p95':>6} {'iters':>5}")
    for lbl, r in res.items():
        gt = (f"{100 * recall_at(r['e_gt'], d):8.1f} {100 * auc(r['s_gt']):7.1f}" if r["e_gt"] else f"{'-':>8} {'-':>7}")
        print(f"{lbl:<22} {100 * recall_at(r['e'], d):12.1f} {100 * recall_at(r['s'], d):10.1f} "
              f"{100 * auc(r['s']):9.1f} {gt} "
              f"{np.median(r['ms']):11.2f} {np.percentile(r['ms'], 95):6.1f} {np.median(r['cpu']):10.2f} "
              f"{np.percentile(r['cpu'], 95):6.1f} {np.median(r['it']):5.0f}")
    print("(ms per part: Refiner.refine on one instance, incl. back-projection of its mask; CPU = process time, "
          "robust to other jobs on a shared machine)")
    if a.per_object:
        o = np.array(oids)
        print("per object ADD(-S)@0.1d (FPFH alone / " + " / ".join(res) + "):")
        for oid in sorted(set(oids)):
            sel = o == oid
            cols = [f"{100 * recall_at(np.asarray(e_init)[sel], d[sel]):5.1f}"]
            cols += [f"{100 * recall_at(np.asarray(r['e'])[sel], d[sel]):5.1f}" for r in res.values()]
            print(f"  obj {oid:2d} ({lib[oid].name}, {'ADD-S' if lib[oid].adds_symmetric else 'ADD'}, "
                  f"n={int(sel.sum())}): " + " ".join(cols))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

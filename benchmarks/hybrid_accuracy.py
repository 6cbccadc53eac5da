"""Accuracy and latency of whole pipelines (GT masks), learned estimator + ICP with and
without the verification-gated classical fallback, against FPFH + RANSAC + ICP.

Each configuration runs ``Pipeline`` (estimate -> refine -> verify [-> fallback]) on the same
generated frames (seed never used in training, visib_fract >= 0.3), collision and grasps off.
Per configuration: ADD(-S)@0.1d (all and per object), ADD-S AUC, the share of instances whose
pose came from the fallback estimator and the share that got any second opinion (the flips of
the learned pose first, see ``Pipeline.verify_and_choose``), and the per-object pipeline time (median and p95 over frames of frame time /
instances), with its ratio to the first configuration's (the FPFH pipeline in the default set).

    python benchmarks/hybrid_accuracy.py --frames 100 --seed 777 --taus 0.1 0.2 0.3 0.5 --threads 1
    python benchmarks/hybrid_accuracy.py --frames 12 --seed 777 --configs product fast --threads 1

``--configs`` runs named configurations (``PipelineConfig.named``) instead, with GT masks and
collision and grasps off, each with its own stages and second opinion. ``--layout upright``
renders the frames with ``SynthConfig.tabletop()`` (parts standing apart in stable poses,
oblique table-top cameras) instead of the default piles; ``--look randomised`` / ``heldout``
renders the piles with the randomised training look or the look outside its ranges; ``--cell`` and ``--synth-config`` give
the cell and SynthConfig fields on top:

    python benchmarks/hybrid_accuracy.py --frames 20 --seed 777 --configs product --threads 1 \
        --layout upright --cell examples/tabletop_cell.yaml
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--estimator", default="pixelfusion-rgbd")
    ap.add_argument("--weights", default=None, help="estimator weights (default: the shipped ones)")
    ap.add_argument("--refiner", default="icp-multiscale")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--seed", type=int, default=777)
    ap.add_argument("--min-visib", type=float, default=0.3)
    ap.add_argument("--taus", type=float, nargs="*", default=[0.1, 0.2, 0.3, 0.5],
                    help="fallback_max_violation values to run")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--configs", nargs="*", default=None,
                    help="named configurations (product, fast, classical) instead of the estimator / tau set")
    ap.add_argument("--layout", choices=("pile", "upright"), default="pile",
                    help="pile: SynthConfig() (default); upright: SynthConfig.tabletop()")
    ap.add_argument("--cell", default=None, help="cell YAML to render in (default: the built-in cell)")
    ap.add_argument("--synth-config", default=None, help="YAML of SynthConfig fields on top of the layout's config")
    ap.add_argument("--look", choices=("default", "randomised", "heldout"), default="default",
                    help="pile look: the generator's default, SynthConfig.randomised(), or heldout_look_config()")
    ap.add_argument("--set", default=None, help='with --configs: further PipelineConfig fields as JSON, e.g. '
                                                '\'{"second_opinion_turns": 0}\'')
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from tqdm import tqdm

    from cellpose6d import Pipeline
    from cellpose6d.cell import Cell
    from cellpose6d.config import CollisionConfig, GraspConfig, PipelineConfig, StageConfig
    from cellpose6d.data.bop import gt_instances
    from cellpose6d.data.synth.config import SynthConfig
    from cellpose6d.data.synth.generator import iter_synth_frames
    from cellpose6d.eval.metrics import add, adds, auc, recall_at
    from cellpose6d.objects.library import load_library

    lib = load_library("builtin", with_grasps=False)
    print(f"command: python {' '.join(sys.argv)}")
    from cellpose6d.data.synth.config import look_config

    synth = SynthConfig.tabletop() if args.layout == "upright" else look_config(args.look)
    if args.synth_config:
        synth = (synth or SynthConfig()).updated_from_yaml(args.synth_config)
    cell = Cell.from_yaml(args.cell) if args.cell else None
    t0, c0 = time.perf_counter(), time.process_time()
    samples = list(iter_synth_frames(lib, args.frames, seed=args.seed, config=synth, cell=cell, progress=True))
    print(f"rendered {len(samples)} frames in {time.perf_counter() - t0:.1f} s wall, {time.process_time() - c0:.1f} s CPU")
    est_params = {"num_threads": args.threads} | ({"weights": args.weights} if args.weights else {})
    off = dict(segmenter=StageConfig("gt"), refiner=StageConfig(args.refiner), collision=CollisionConfig(enabled=False),
               grasps=GraspConfig(enabled=False), num_threads=args.threads)
    no_fb = dict(fallback_estimator=None, fallback_max_violation=None)
    configs = {f"fpfh + {args.refiner}": PipelineConfig(estimator=StageConfig("fpfh"), **off, **no_fb),
               f"{args.estimator} + {args.refiner}": PipelineConfig(estimator=StageConfig(args.estimator, est_params),
                                                                   **off, **no_fb)}
    # The product default's second-opinion estimator (its FPFH parameters), else plain FPFH.
    fallback = PipelineConfig.product_default().fallback_estimator or StageConfig("fpfh")
    for tau in args.taus:
        configs[f"{args.estimator} + {args.refiner}, fallback fpfh @ viol > {tau:g}"] = PipelineConfig(
            estimator=StageConfig(args.estimator, est_params), fallback_estimator=fallback,
            fallback_max_violation=tau, **off)
    if args.configs:
        off.pop("refiner")
        extra = json.loads(args.set) if args.set else {}
        configs = {name: PipelineConfig.named(name).replace(**off, **extra) for name in args.configs}
    table = {}
    for name, cfg in configs.items():
        pipe = Pipeline(lib, None, cfg)
        e_s, e_a, sym, diam, objs, fb, so, ms, viol = [], [], [], [], [], [], [], [], []
        for s in tqdm(samples, desc=name[:40], unit="frame"):
            insts, gts = gt_instances(s, lib, args.min_visib)
            if not insts:
                continue
            t0 = time.perf_counter()
            res = {r.instance_id: r for r in pipe(s.frame, instances=insts)}
            ms.append((time.perf_counter() - t0) * 1e3 / len(insts))
            for inst, g in zip(insts, gts):
                m, r = lib[g.obj_id], res.get(inst.instance_id)
                objs.append(m.name), sym.append(m.adds_symmetric), diam.append(m.diameter)
                if r is None:
                    e_s.append(np.inf), e_a.append(np.inf), fb.append(False), so.append(False), viol.append(np.nan)
                    continue
                viol.append(r.verification.free_space_violation if r.verification is not None else np.nan)
                Re, te, Rg, tg = r.T_cam_obj[:3, :3], r.T_cam_obj[:3, 3], g.T_cam_obj[:3, :3], g.T_cam_obj[:3, 3]
                e_s.append(adds(Re, te, Rg, tg, m.points)), e_a.append(add(Re, te, Rg, tg, m.points))
                fb.append(r.estimator != pipe.estimator.name)
                so.append(fb[-1] or any(n.startswith("second opinion") for n in r.notes))
        e = np.where(np.asarray(sym), e_s, e_a)
        d, o = np.asarray(diam), np.asarray(objs)
        table[name] = {"n": len(e), "add(s)_0.1d": float(recall_at(e, d, 0.1)), "adds_auc": float(auc(np.asarray(e_s))),
                       "add(s)_0.1d_per_object": {k: float(recall_at(e[o == k], d[o == k], 0.1)) for k in sorted(set(objs))},
                       "fallback_share": float(np.mean(fb)), "second_opinion_share": float(np.mean(so)),
                       "ms_per_object_median": float(np.median(ms)),
                       "ms_per_object_p95": float(np.percentile(ms, 95))}
        if cfg.fallback_estimator is None and args.estimator in name:
            # Which poses a second opinion would be asked for: the violation of each refined
            # learned pose against its error.
            v, err = np.asarray(viol), e / d
            for tau in args.taus:
                hit = v > tau
                table[name][f"trigger_{tau:g}"] = {"n": int(hit.sum()), "err_over_d": sorted(err[hit].round(3).tolist()),
                                                   "missed_over_0.1d": int(((err > 0.1) & ~hit).sum())}
                print(f"{name}: violation > {tau:g} on {int(hit.sum())} of {len(v)} poses, ADD(S)/d of those "
                      f"{sorted(err[hit].round(3).tolist())}; poses > 0.1 d below it: {int(((err > 0.1) & ~hit).sum())}")
    base = table.get(f"fpfh + {args.refiner}", next(iter(table.values())))["ms_per_object_median"]
    print(f"\n{'pipeline':60s} {'n':>4s} {'ADD(S)<0.1d':>11s} {'ADD-S AUC':>9s} {'fallback':>8s} {'2nd op.':>7s} "
          f"{'ms/obj med':>10s} {'p95':>6s} {'speed-up':>8s}")
    for name, r in table.items():
        r["speedup_vs_fpfh"] = base / r["ms_per_object_median"]
        print(f"{name:60s} {r['n']:4d} {r['add(s)_0.1d']:11.3f} {r['adds_auc']:9.3f} {r['fallback_share']:8.3f} "
              f"{r['second_opinion_share']:7.3f} "
              f"{r['ms_per_object_median']:10.1f} {r['ms_per_object_p95']:6.1f} {r['speedup_vs_fpfh']:8.2f}")
    print("\nADD(S)<0.1d per object:")
    for name, r in table.items():
        print(f"{name:60s} " + " ".join(f"{k} {v:.2f}" for k, v in r["add(s)_0.1d_per_object"].items()))
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "table": table}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Paired accuracy / latency table of the learned estimators on generated bin frames.

For each estimator (weights from --weights-dir): initial poses, after the learned refiner
(M = 1, 2, 4) and after Open3D ICP from the same initial poses; optionally the classical
FPFH + RANSAC estimator (+ ICP) on the same frames. GT masks, visib_fract >= 0.3, frames
from the synthetic generator with a seed never used in training.

    python benchmarks/learned_accuracy.py --weights-dir objects/weights \\
        --estimators pixelfusion-rgbd pixelfusion-depth --frames 100 --seed 777 --fpfh --json out.json
"""
from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import torch


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights-dir", default=None, help="folder with NAME.pt and NAME-refiner.pt (default objects/weights)")
    ap.add_argument("--estimators", nargs="+", default=["pixelfusion-rgbd", "pixelfusion-depth"])
    ap.add_argument("--objects", default="builtin")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--seed", type=int, default=777)
    ap.add_argument("--min-visib", type=float, default=0.3)
    ap.add_argument("--icp", default="icp-p2l", help="registered ICP refiner to compare with")
    ap.add_argument("--fpfh", action="store_true", help="also run the classical FPFH + RANSAC estimator")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from cellpose6d import registry
    from cellpose6d.data.synth.generator import iter_synth_frames
    from cellpose6d.estimate.crops import repo_weights_dir
    from cellpose6d.objects.library import load_library
    from cellpose6d.refine.learned import LearnedRefiner
    from cellpose6d.train.validate import evaluate_frames

    wdir = Path(args.weights_dir) if args.weights_dir else repo_weights_dir()
    lib = load_library(args.objects, with_grasps=False)
    print(f"command: python {' '.join(sys.argv)}")
    t0 = time.perf_counter()
    samples = list(iter_synth_frames(lib, args.frames, seed=args.seed, progress=True))
    print(f"{args.frames} frames (seed {args.seed}) generated in {time.perf_counter() - t0:.0f} s; "
          f"torch threads {torch.get_num_threads()}")
    icp = registry.create("refiner", args.icp)
    table: dict[str, dict] = {}
    for name in args.estimators:
        est = registry.create("estimator", name, weights=wdir / f"{name}.pt", num_threads=args.threads)
        refiners = {f"learned x{m}": LearnedRefiner(weights=wdir / f"{name}-refiner.pt", iterations=m,
                                                    num_threads=args.threads) for m in (1, 2, 4)}
        refiners[args.icp] = icp
        # the product's chain: one learned iteration, then ICP
        refiners[f"learned x1+{args.icp}"] = registry.create("refiner", "chain", stages=[
            {"name": "learned", "params": {"weights": str(wdir / f"{name}-refiner.pt"), "iterations": 1,
                                           "num_threads": args.threads}}, args.icp])
        table[name] = evaluate_frames(est, refiners, lib, samples, args.min_visib)
    if args.fpfh:
        table["fpfh"] = evaluate_frames(registry.create("estimator", "fpfh"), {args.icp: icp}, lib, samples,
                                        args.min_visib)
    print(f"\n{'estimator':18s} {'stage':22s} {'n':>5s} {'ADD(S)<0.1d':>11s} {'ADD-S AUC':>9s} {'ADD(S) AUC':>10s} "
          f"{'ms/obj med':>10s} {'p95':>7s}")
    for name, stages in table.items():
        for stage, r in stages.items():
            print(f"{name:18s} {stage:22s} {r['n']:5d} {r['add(s)_0.1d']:11.3f} {r['adds_auc']:9.3f} "
                  f"{r['add(s)_auc']:10.3f} {r['ms_per_object_median']:10.1f} {r['ms_per_object_p95']:7.1f}")
    print("\nADD(S)<0.1d per object:")
    for name, stages in table.items():
        for stage, r in stages.items():
            print(f"{name:18s} {stage:22s} " + " ".join(f"{o} {v:.2f}" for o, v in r["add(s)_0.1d_per_object"].items()))
    print(f"\npeak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "table": table}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

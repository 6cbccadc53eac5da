"""The papers' refiner (global head) vs the dense refiner vs ICP, from the same initial poses.

For each learned estimator with shipped weights (objects/weights/ or --weights-dir): the
initial poses, then from those same poses the dense-head refiner (``learned``), the
global-head refiner (``learned-global``, where its weights exist) and Open3D ICP, on
generated bin frames with GT masks (visib_fract >= 0.3) rendered with a seed never used in
training, randomised looks by default. ADD(-S)@0.1d and ms per part (median) per stage.

    python benchmarks/refiner_heads.py --frames 40 --seed 6160 --look randomised --json out/heads.json
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights-dir", default=None, help="folder with NAME.pt, NAME-refiner.pt, NAME-refiner-global.pt")
    ap.add_argument("--estimators", nargs="+", default=None, help="default: every learned estimator with weights")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--seed", type=int, default=6160)
    ap.add_argument("--look", choices=("default", "randomised"), default="randomised")
    ap.add_argument("--iterations", type=int, default=2, help="learned refiner iterations M (both heads)")
    ap.add_argument("--icp", default="icp-multiscale", help="registered ICP refiner to compare with")
    ap.add_argument("--min-visib", type=float, default=0.3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from cellpose6d import registry
    from cellpose6d.data.synth.config import SynthConfig
    from cellpose6d.data.synth.generator import iter_synth_frames
    from cellpose6d.estimate.crops import repo_weights_dir
    from cellpose6d.objects.library import load_builtin
    from cellpose6d.refine.learned import HEAD_NAMES, HEAD_SUFFIX, LearnedRefiner
    from cellpose6d.train.validate import evaluate_frames

    wdir = Path(args.weights_dir) if args.weights_dir else repo_weights_dir()
    names = args.estimators or [e for e in registry.ESTIMATORS if e != "fpfh" and (wdir / f"{e}.pt").is_file()]
    lib = load_builtin(with_grasps=False)
    print(f"command: python {' '.join(sys.argv)}")
    t0 = time.perf_counter()
    config = SynthConfig.randomised() if args.look == "randomised" else None
    samples = list(iter_synth_frames(lib, args.frames, seed=args.seed, config=config, progress=True))
    print(f"{args.frames} frames (seed {args.seed}, {args.look} look) in {time.perf_counter() - t0:.0f} s")
    icp = registry.create("refiner", args.icp)
    table: dict[str, dict] = {}
    for name in names:
        est = registry.create("estimator", name, weights=wdir / f"{name}.pt", num_threads=args.threads)
        refiners = {}
        for head in ("dense", "global"):
            w = wdir / f"{name}-{HEAD_SUFFIX[head]}.pt"
            if w.is_file():
                refiners[HEAD_NAMES[head]] = LearnedRefiner(weights=w, head=head, estimator_weights=wdir / f"{name}.pt",
                                                            iterations=args.iterations, num_threads=args.threads)
        refiners[args.icp] = icp
        table[name] = evaluate_frames(est, refiners, lib, samples, args.min_visib)
    stages = ["initial", HEAD_NAMES["dense"], HEAD_NAMES["global"], args.icp]
    head = ["estimator", "n"] + [f"{s} ADD(-S)@0.1d %" for s in stages] + [f"{s} ms/part" for s in stages]
    print("\n| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for name, res in table.items():
        cell = [f"{100 * res[s]['add(s)_0.1d']:.1f}" if s in res else "–" for s in stages]
        ms = [f"{res[s]['ms_per_object_median']:.1f}" if s in res else "–" for s in stages]
        print(f"| {name} | {res['initial']['n']} | " + " | ".join(cell + ms) + " |")
    print("\nADD(-S)@0.1d per object:")
    for name, res in table.items():
        for s, r in res.items():
            print(f"{name:18s} {s:16s} " + " ".join(f"{o} {v:.2f}" for o, v in r["add(s)_0.1d_per_object"].items()))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"args": vars(args), "table": table}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

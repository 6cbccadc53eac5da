"""The papers' refiner (global head) vs the dense refiner vs ICP, from the same initial poses.

For each learned estimator with shipped weights (objects/weights/ or --weights-dir): the
initial poses, then from those same poses the dense-head refiner (``learned``), the
global-head refiner (``learned-global``, where its weights exist) and Open3D ICP, on
generated bin frames with GT masks (visib_fract >= 0.3) rendered with a seed never used in
training, randomised looks by default (``--look heldout``: the look outside the training
ranges, ``--sensor``: another depth-sensor model). Each learned head runs without and with
its depth-verification guard (``verify_guard``; ``--guard``). ADD(-S)@0.1d and ms per part
(median) per stage.

    python benchmarks/refiner_heads.py --frames 40 --seed 6160 --look randomised --json out/heads.json
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch


def stage_name(refiner: str, guard: bool) -> str:
    return f"{refiner} +verify" if guard else refiner


def look_config(look: str, sensor: str | None):
    """The generator's SynthConfig for a look name, with its sensor model overridden."""
    import dataclasses

    from cellpose6d.data.synth.config import look_config as named_look

    config = named_look(look)
    return config if sensor is None else dataclasses.replace(config, sensor=sensor).validate()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights-dir", default=None, help="folder with NAME.pt, NAME-refiner.pt, NAME-refiner-global.pt")
    ap.add_argument("--estimators", nargs="+", default=None, help="default: every learned estimator with weights")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--seed", type=int, default=6160)
    ap.add_argument("--look", choices=("default", "randomised", "heldout"), default="randomised",
                    help="heldout: cellpose6d.train.segmenter.heldout_look_config(), outside the training ranges")
    ap.add_argument("--sensor", default=None, help="override the look's depth-sensor model (SynthConfig.sensor)")
    ap.add_argument("--guard", choices=("off", "on", "both"), default="both",
                    help="learned refiners without / with the verify guard, or both side by side")
    ap.add_argument("--iterations", type=int, default=2, help="learned refiner iterations M (both heads)")
    ap.add_argument("--icp", default="icp-multiscale", help="registered ICP refiner to compare with")
    ap.add_argument("--min-visib", type=float, default=0.3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from cellpose6d import registry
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
    config = look_config(args.look, args.sensor)
    samples = list(iter_synth_frames(lib, args.frames, seed=args.seed, config=config, progress=True))
    print(f"{args.frames} frames (seed {args.seed}, {args.look} look, sensor {config.sensor}) in "
          f"{time.perf_counter() - t0:.0f} s")
    guards = {"off": (False,), "on": (True,), "both": (False, True)}[args.guard]
    icp = registry.create("refiner", args.icp)
    table: dict[str, dict] = {}
    for name in names:
        est = registry.create("estimator", name, weights=wdir / f"{name}.pt", num_threads=args.threads)
        refiners = {}
        for head in ("dense", "global"):
            w = wdir / f"{name}-{HEAD_SUFFIX[head]}.pt"
            for g in guards if w.is_file() else ():
                refiners[stage_name(HEAD_NAMES[head], g)] = LearnedRefiner(
                    weights=w, head=head, estimator_weights=wdir / f"{name}.pt", iterations=args.iterations,
                    num_threads=args.threads, verify_guard=g)
        refiners[args.icp] = icp
        c0 = time.process_time()
        table[name] = evaluate_frames(est, refiners, lib, samples, args.min_visib)
        print(f"{name}: {time.process_time() - c0:.0f} s CPU")
    stages = ["initial", *(stage_name(HEAD_NAMES[h], g) for h in ("dense", "global") for g in guards), args.icp]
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

"""Accuracy / latency of learned-estimator weights (e.g. a network and its ablation variants)
on held-out generated bin frames, initial and after Open3D ICP refiners from the same initial poses.

Each ``--weights NAME=PATH`` is loaded through the registry estimator NAME (the checkpoint's
net_kwargs rebuild its architecture, ablation switches included). Frames come from the
synthetic generator with ``--seed`` (never a training seed) and the look ``--look``; GT
masks, visib_fract >= 0.3. Per variant: ADD(-S)@0.1d (also per object), parameters, the
network settings, ms per part (median, p95; whole ``estimate()``, then the ICP step; and the
network alone on batches of ``--parts`` prepared crops), and the training time and
validation figure from the manifest beside the weights (if any).

    python benchmarks/network_variants.py --weights dmg6d-depth=objects/weights/dmg6d-depth.pt \\
        --frames 60 --seed 777 --look randomised --icp icp-p2l icp-multiscale --json out/dmg6d_variants.json
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", nargs="+", required=True, metavar="NAME=PATH",
                    help="registry estimator name = weights file (a label may follow: NAME=PATH:LABEL)")
    ap.add_argument("--objects", default="builtin")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--seed", type=int, default=777)
    ap.add_argument("--look", choices=("default", "randomised"), default="randomised")
    ap.add_argument("--min-visib", type=float, default=0.3)
    ap.add_argument("--icp", nargs="*", default=["icp-p2l"],
                    help="registered ICP refiners, each from the same initial poses (none given = initial poses only)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--parts", type=int, default=5, help="crops per batch of the network-alone latency")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from cellpose6d import registry
    from cellpose6d.data.synth.config import SynthConfig
    from cellpose6d.data.synth.generator import iter_synth_frames
    from cellpose6d.data.bop import gt_instances
    from cellpose6d.errors import ConfigError
    from cellpose6d.estimate.crops import collate
    from cellpose6d.nn.crop_net import declared_settings
    from cellpose6d.objects.library import load_library
    from cellpose6d.train.validate import evaluate_frames

    variants = []
    for item in args.weights:
        name, eq, rest = item.partition("=")
        path, _, label = rest.partition(":")
        if not eq or not path:
            raise ConfigError(f"--weights wants NAME=PATH[:LABEL], got {item!r}")
        variants.append((name, Path(path), label or f"{name} ({Path(path).name})"))
    lib = load_library(args.objects, with_grasps=False)
    print(f"command: python {' '.join(sys.argv)}")
    cfg = SynthConfig.randomised() if args.look == "randomised" else None
    t0 = time.perf_counter()
    samples = list(iter_synth_frames(lib, args.frames, seed=args.seed, config=cfg, progress=True))
    print(f"{args.frames} frames (seed {args.seed}, look {args.look}) generated in {time.perf_counter() - t0:.0f} s; "
          f"torch threads {torch.get_num_threads()}")
    refiners = {name: registry.create("refiner", name) for name in args.icp}
    table: dict[str, dict] = {}
    for name, path, label in variants:
        est = registry.create("estimator", name, weights=path, num_threads=args.threads)
        man_path = path.with_name(path.stem + ".manifest.json")
        man_path = man_path if man_path.is_file() else path.with_name("manifest.json")
        man = json.loads(man_path.read_text()) if man_path.is_file() else {}
        kw = est.meta.get("net_kwargs", {})
        row = {"estimator": name, "weights": str(path),
               "params": int(sum(p.numel() for p in est.net.parameters())),
               "net_settings": {k: kw.get(k, v) for k, v in declared_settings(type(est.net)).items()},
               "train_time_s": man.get("train_time_s"),
               "val_recall_0.1d": (man.get("estimator_val") or {}).get("recall_0.1d"),
               "results": evaluate_frames(est, refiners, lib, samples, args.min_visib),
               "network_ms_per_part": network_latency(est, samples, lib, args.parts, args.min_visib, gt_instances,
                                                      collate)}
        table[label] = row
        r = row["results"]
        nl = row["network_ms_per_part"]
        print(f"{label}: " + ", ".join(f"{k} {v['add(s)_0.1d']:.3f}" for k, v in r.items()) +
              f"; network alone {nl['median']:.1f} ms per part (p95 {nl['p95']:.1f}, {args.parts} per batch)", flush=True)

    print(f"\n{'variant':34s} {'params':>8s} {'stage':14s} {'n':>5s} {'ADD(S)<0.1d':>11s} {'ms/part med':>11s} "
          f"{'p95':>6s} {'train s':>8s}")
    for label, row in table.items():
        for stage, r in row["results"].items():
            ts = row["train_time_s"]
            print(f"{label:34s} {row['params']:8d} {stage:14s} {r['n']:5d} {r['add(s)_0.1d']:11.3f} "
                  f"{r['ms_per_object_median']:11.1f} {r['ms_per_object_p95']:6.1f} "
                  f"{'' if ts is None else f'{ts:.0f}':>8s}")
    print("\nADD(S)<0.1d per object:")
    for label, row in table.items():
        for stage, r in row["results"].items():
            print(f"{label:34s} {stage:14s} " + " ".join(f"{o} {v:.2f}" for o, v in r["add(s)_0.1d_per_object"].items()))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"args": vars(args), "table": table}, indent=2))
    return 0


def network_latency(est, samples, lib, parts: int, min_visib: float, gt_instances, collate) -> dict[str, float]:
    """ms per part of ``est.run_network`` on batches of ``parts`` prepared crops (crop
    building excluded): median and p95 over the batches."""
    import numpy as np

    crops, idx = [], []
    for s in samples:
        insts, _ = gt_instances(s, lib, min_visib)
        for inst in insts:
            c = est.crop_instance(s.frame, inst)
            if not isinstance(c, str) and inst.obj_ids and inst.obj_ids[0] in est.obj_index:
                crops.append(c)
                idx.append(est.obj_index[inst.obj_ids[0]])
    ts = []
    for i in range(0, len(crops) - parts + 1, parts):
        batch = collate(crops[i:i + parts], idx[i:i + parts], est.device)
        t0 = time.perf_counter()
        est.run_network(batch)
        ts.append((time.perf_counter() - t0) * 1e3 / parts)
    return {"median": float(np.median(ts)), "p95": float(np.percentile(ts, 95)), "batches": len(ts)}


if __name__ == "__main__":
    sys.exit(main())

"""ms per part of the shipped learned crop estimators at 5 parts per call, network alone and whole ``estimate()``.

Generated bin frames (randomised look, ``--seed``) with at least ``--parts`` parts whose
visible fraction is >= 0.3; each call poses the first ``--parts`` GT instances of one frame
(the frames taken in turn). For every estimator, backend (``torch``, ``onnx``) and thread
count, a worker process loads the shipped weights (objects/weights/) and times, per call:

- ``network``: ``run_network`` on the call's collated crops (one batch of ``--parts``);
- ``estimate``: the whole ``estimate()`` (crop building, network, pose selection, hypotheses);
- ``crops``: building the call's crops alone;

median / p95 wall ms per part over ``--calls`` calls (after ``--warmup``), the median process
CPU ms per part beside them, and the worker's peak resident memory (MB). Workers run one
after another, so their timings do not overlap; with ``--code DIR [DIR ...]`` every case runs
once per code tree (``PYTHONPATH=DIR`` for its worker), the trees alternating case by case,
so that a change can be timed against the code before it in one run. The 1-minute load
average is printed before and after.

    python benchmarks/network_latency.py --threads 1 2 --backends torch onnx --json out/network_latency.json
    python benchmarks/network_latency.py --estimators dmg6d-depth --backends torch --threads 2 --calls 40
"""
from __future__ import annotations

import argparse
import json
import os
import pickle
import resource
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

ESTIMATORS = ("dmg6d-depth", "cgaf-rgbd", "cgaf-depth", "gfanet-rgbd")


def stats(a: list[float]) -> dict[str, float]:
    x = np.asarray(a)
    return {"median": float(np.median(x)), "p95": float(np.percentile(x, 95))}


def make_frames(n: int, parts: int, seed: int, min_visib: float) -> list:
    """``n`` (frame, instances) pairs: generated frames with >= ``parts`` GT instances of
    visib_fract >= ``min_visib``, the first ``parts`` of them."""
    from dataclasses import replace

    from cellpose6d.data.bop import gt_instances
    from cellpose6d.data.synth.config import SynthConfig
    from cellpose6d.data.synth.generator import iter_synth_frames
    from cellpose6d.errors import InputError
    from cellpose6d.objects.library import load_library

    lib = load_library("builtin", with_grasps=False)
    cfg = replace(SynthConfig.randomised(), min_parts=parts + 2, max_parts=parts + 3)
    out = []
    for s in iter_synth_frames(lib, 4 * n, seed=seed, config=cfg):
        insts, _ = gt_instances(s, lib, min_visib)
        if len(insts) >= parts:
            out.append((s.frame, insts[:parts]))
        if len(out) == n:
            return out
    raise InputError(f"only {len(out)} of {4 * n} generated frames have {parts} parts with visib_fract >= {min_visib}")


def worker(args: argparse.Namespace) -> int:
    """One case: time ``args.estimators[0]`` with ``args.backends[0]`` on ``args.threads[0]``
    threads over the pickled frames; print one JSON line."""
    import torch

    threads = args.threads[0]
    torch.set_num_threads(threads)
    from cellpose6d import registry
    from cellpose6d.estimate.crops import collate
    from cellpose6d.objects.library import load_library

    with open(args.worker, "rb") as f:
        frames = pickle.load(f)
    lib = load_library("builtin", with_grasps=False)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    name, backend = args.estimators[0], args.backends[0]
    t0 = time.perf_counter()
    est = registry.create("estimator", name, num_threads=threads, backend=backend)
    batches = []
    for frame, insts in frames:
        crops = [est.crop_instance(frame, i) for i in insts]
        batches.append(collate(crops, [est.obj_index[i.obj_ids[0]] for i in insts], est.device))
    with torch.inference_mode():
        est.run_network(batches[0])            # an onnx backend exports or loads its graph here
    load_s = time.perf_counter() - t0
    res: dict[str, list[float]] = {"network": [], "estimate": [], "crops": []}
    cpu: dict[str, list[float]] = {k: [] for k in res}
    for r in range(args.warmup + args.calls):
        j = r % len(frames)
        frame, insts = frames[j]
        n = len(insts)
        steps = {
            "network": lambda: est.run_network(batches[j]),
            "estimate": lambda: est.estimate(frame, insts, lib),
            "crops": lambda: [est.crop_instance(frame, i) for i in insts],
        }
        for k, fn in steps.items():
            c0, w0 = time.process_time(), time.perf_counter()
            fn()
            w, c = time.perf_counter() - w0, time.process_time() - c0
            if r >= args.warmup:
                res[k].append(w * 1e3 / n)
                cpu[k].append(c * 1e3 / n)
    out = {"estimator": name, "backend": backend, "threads": threads, "code": os.environ.get("PYTHONPATH", ""),
           "parts": len(frames[0][1]), "calls": args.calls, "load_s": load_s,
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "rss_before_mb": rss0}
    for k in res:
        out[k] = {**stats(res[k]), "cpu_median": float(np.median(cpu[k]))}
    print("RESULT " + json.dumps(out), flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--estimators", nargs="+", default=list(ESTIMATORS))
    ap.add_argument("--backends", nargs="+", default=["torch", "onnx"], choices=["torch", "onnx"])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--parts", type=int, default=5, help="parts per estimate() call")
    ap.add_argument("--frames", type=int, default=4, help="distinct frames the calls cycle through")
    ap.add_argument("--seed", type=int, default=6160, help="seed of the generated frames")
    ap.add_argument("--min-visib", type=float, default=0.3)
    ap.add_argument("--calls", type=int, default=30, help="timed calls per case")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--code", nargs="+", default=None, metavar="DIR",
                    help="code trees to time against each other (PYTHONPATH of the workers; default: as installed)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return worker(args)

    print("command: python " + " ".join([os.path.relpath(sys.argv[0]), *sys.argv[1:]]))
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    frames = make_frames(args.frames, args.parts, args.seed, args.min_visib)
    print(f"{len(frames)} frames of {args.parts} parts (seed {args.seed}) in {time.perf_counter() - t0:.0f} s; "
          f"load average {load0[0]:.2f} on {os.cpu_count()} CPUs", flush=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        fpath = Path(tmp) / "frames.pkl"
        fpath.write_bytes(pickle.dumps(frames))
        for name in args.estimators:
            for backend in args.backends:
                for n in args.threads:
                    for code in args.code or [None]:
                        env = dict(os.environ)
                        if code is not None:
                            env["PYTHONPATH"] = str(Path(code).resolve())
                        cmd = [sys.executable, sys.argv[0], "--worker", str(fpath), "--estimators", name,
                               "--backends", backend, "--threads", str(n), "--calls", str(args.calls),
                               "--warmup", str(args.warmup)]
                        p = subprocess.run(cmd, env=env, capture_output=True, text=True)
                        line = [x for x in p.stdout.splitlines() if x.startswith("RESULT ")]
                        if p.returncode or not line:
                            print(f"{name} {backend} {n} thread(s): failed (rc {p.returncode})\n{p.stderr[-2000:]}")
                            continue
                        row = json.loads(line[-1][7:])
                        rows.append(row)
                        tag = f" [{row['code']}]" if code is not None else ""
                        print(f"{name:12s} {backend:5s} {n} thr{tag}: network {row['network']['median']:6.1f} / "
                              f"{row['network']['p95']:6.1f} (CPU {row['network']['cpu_median']:6.1f}), estimate "
                              f"{row['estimate']['median']:6.1f} / {row['estimate']['p95']:6.1f} (CPU "
                              f"{row['estimate']['cpu_median']:6.1f}), crops {row['crops']['median']:5.1f} ms per "
                              f"part; peak RSS {row['peak_rss_mb']:.0f} MB", flush=True)
    load1 = os.getloadavg()
    print(f"load average at the end {load1[0]:.2f}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({
            "date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "args": vars(args),
            "load_average": [load0[0], load1[0]], "cpus": os.cpu_count(), "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""CPU and wall time of the centre-voting segmenter's ``segment()`` per frame, split into the
network pass, the input preparation and output handling around it (resizing, hole filling,
the normal-angle image, mirroring, softmax) and the post-processing, itself split into the
mean shift (:func:`~cellpose6d.segment.centervote.cluster_votes`), the cell test (the
background segmenter's ``cell_hits``, in the mask checks and the growth), the mask growth
without its cell tests and the rest (vote back-projection, mask upsampling, class ranking,
reach test), on generated bin frames with the generator's cell.

Frames: ``--default`` 6-part default-look frames (seed 5), ``--randomised`` frames of the
randomised look (seed 7500) and ``--heldout`` of the held-out look (seed 7501). Process CPU
time (robust to other jobs on the machine, unlike wall time; with ``--threads`` > 1 it adds
up the threads), median over frames x ``--reps``; wall time of the whole call beside it.

    python benchmarks/segment_latency.py [--segmenter centervote-rgbd] [--params '{"mirror": false}']
        [--threads 1] [--reps 2] [--profile 30] [--json]
"""
from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import pstats
import time

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--segmenter", default="centervote-rgbd")
    ap.add_argument("--params", default="{}", help="segmenter parameters as JSON")
    ap.add_argument("--default", type=int, default=8)
    ap.add_argument("--randomised", type=int, default=6)
    ap.add_argument("--heldout", type=int, default=6)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--reps", type=int, default=2, help="calls per frame")
    ap.add_argument("--profile", type=int, default=0, help="print the top-N functions by own CPU time")
    ap.add_argument("--json", action="store_true", help="also print the medians as one JSON line")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    from cellpose6d.cell import default_cell
    from cellpose6d.data.synth.config import SynthConfig
    from cellpose6d.data.synth.generator import iter_synth_frames
    from cellpose6d.objects.library import load_library
    from cellpose6d.registry import create
    from cellpose6d.segment import centervote
    from cellpose6d.train.segmenter import heldout_look_config

    lib = load_library("builtin", with_grasps=False)
    frames = [s.frame for seed, cfg, n in ((5, SynthConfig(min_parts=6, max_parts=6), args.default),
                                           (7500, SynthConfig.randomised(), args.randomised),
                                           (7501, heldout_look_config(), args.heldout)) if n
              for s in iter_synth_frames(lib, n, seed=seed, config=cfg)]
    cell = default_cell()
    seg = create("segmenter", args.segmenter, threads=args.threads, **json.loads(args.params))
    acc = dict.fromkeys(("net", "maps", "meanshift", "cell", "grow", "grow_cell"), 0.0)

    def timed(key, fn):
        def f(*a, **k):
            c0 = time.process_time()
            try:
                return fn(*a, **k)
            finally:
                acc[key] += (time.process_time() - c0) * 1e3
        return f

    seg.predict_maps = timed("maps", seg.predict_maps)
    centervote.cluster_votes = timed("meanshift", centervote.cluster_votes)
    in_grow = [False]
    cell_hits = seg._background.cell_hits

    def timed_cell(*a, **k):
        c0 = time.process_time()
        try:
            return cell_hits(*a, **k)
        finally:
            dt = (time.process_time() - c0) * 1e3
            acc["cell"] += dt
            acc["grow_cell"] += dt if in_grow[0] else 0.0

    def timed_grow(*a, **k):
        in_grow[0] = True
        try:
            return grow(*a, **k)
        finally:
            in_grow[0] = False

    seg._background.cell_hits = timed_cell
    grow = seg._grow
    seg._grow = timed("grow", timed_grow)
    if seg.onnx is None:
        seg.net.forward = timed("net", seg.net.forward)
    else:  # the onnxruntime session behind a timed call
        seg.onnx = type("TimedOnnx", (), {"__call__": staticmethod(timed("net", seg.onnx))})()
    seg.segment(frames[0], lib, cell)  # warm-up
    rows, n_inst = [], 0
    prof = cProfile.Profile(time.process_time) if args.profile else None
    load0 = os.getloadavg()[0]
    for f in frames:
        for _ in range(args.reps):
            for k in acc:
                acc[k] = 0.0
            acc["grow_cell"] = 0.0
            if prof:
                prof.enable()
            c0, w0 = time.process_time(), time.perf_counter()
            out = seg.segment(f, lib, cell)
            c, w = (time.process_time() - c0) * 1e3, (time.perf_counter() - w0) * 1e3
            if prof:
                prof.disable()
            post = c - acc["maps"]
            # the growth's own cell tests are counted as the cell test's (timed inside the growth's time)
            rows.append((c, acc["net"], acc["maps"] - acc["net"], post, acc["meanshift"], acc["cell"],
                         acc["grow"] - acc["grow_cell"], post - acc["meanshift"] - acc["cell"] - acc["grow"] + acc["grow_cell"], w))
        n_inst += len(out)
    r = np.median(np.asarray(rows), axis=0)
    print(f"{args.segmenter} {args.params}, {len(frames)} frames x {args.reps}, {n_inst} instances, threads {args.threads}, "
          f"load average {load0:.1f} -> {os.getloadavg()[0]:.1f}")
    print(f"segment() CPU ms, median: total {r[0]:.1f}, network {r[1]:.1f}, input preparation + output handling "
          f"{r[2]:.1f}, post-processing {r[3]:.1f} (mean shift {r[4]:.1f}, cell test {r[5]:.1f}, growth {r[6]:.1f}, "
          f"rest {r[7]:.1f}); wall ms, median: {r[8]:.1f}")
    if args.json:
        print(json.dumps({"params": json.loads(args.params), "threads": args.threads, **{k: round(float(v), 2) for k, v in zip(
            ("total", "network", "input_output", "post", "meanshift", "cell", "grow", "rest", "wall"), r)}}))
    if prof:
        s = io.StringIO()
        pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(args.profile)
        print(s.getvalue())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

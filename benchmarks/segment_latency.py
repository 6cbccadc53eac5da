"""CPU time of the centre-voting segmenter's ``segment()`` per frame, split into the network
pass, the input preparation and output handling around it (resizing, hole filling, the
normal-angle image, mirroring, softmax) and the post-processing (vote clustering, the cell
and reach checks, mask growth), on generated bin frames with the generator's cell.

Frames: ``--default`` 6-part default-look frames (seed 5), ``--randomised`` frames of the
randomised look (seed 7500) and ``--heldout`` of the held-out look (seed 7501). Process CPU
time (robust to other jobs on the machine, unlike wall time), median over frames x ``--reps``.

    python benchmarks/segment_latency.py [--segmenter centervote-rgbd] [--params '{"mirror": false}']
        [--threads 1] [--reps 2] [--profile 30]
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
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    from cellpose6d.cell import default_cell
    from cellpose6d.data.synth.config import SynthConfig
    from cellpose6d.data.synth.generator import iter_synth_frames
    from cellpose6d.objects.library import load_library
    from cellpose6d.registry import create
    from cellpose6d.train.segmenter import heldout_look_config

    lib = load_library("builtin", with_grasps=False)
    frames = [s.frame for seed, cfg, n in ((5, SynthConfig(min_parts=6, max_parts=6), args.default),
                                           (7500, SynthConfig.randomised(), args.randomised),
                                           (7501, heldout_look_config(), args.heldout)) if n
              for s in iter_synth_frames(lib, n, seed=seed, config=cfg)]
    cell = default_cell()
    seg = create("segmenter", args.segmenter, threads=args.threads, **json.loads(args.params))
    acc = {"net": 0.0, "maps": 0.0}

    def timed(key, fn):
        def f(*a, **k):
            c0 = time.process_time()
            try:
                return fn(*a, **k)
            finally:
                acc[key] += (time.process_time() - c0) * 1e3
        return f

    seg.predict_maps = timed("maps", seg.predict_maps)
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
            acc["net"] = acc["maps"] = 0.0
            if prof:
                prof.enable()
            c0 = time.process_time()
            out = seg.segment(f, lib, cell)
            c = (time.process_time() - c0) * 1e3
            if prof:
                prof.disable()
            rows.append((c, acc["net"], acc["maps"] - acc["net"], c - acc["maps"]))
        n_inst += len(out)
    r = np.median(np.asarray(rows), axis=0)
    print(f"{args.segmenter} {args.params}, {len(frames)} frames x {args.reps}, {n_inst} instances, threads {args.threads}, "
          f"load average {load0:.1f} -> {os.getloadavg()[0]:.1f}")
    print(f"segment() CPU ms, median: total {r[0]:.1f}, network {r[1]:.1f}, input preparation + output handling "
          f"{r[2]:.1f}, post-processing {r[3]:.1f}")
    if prof:
        s = io.StringIO()
        pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(args.profile)
        print(s.getvalue())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

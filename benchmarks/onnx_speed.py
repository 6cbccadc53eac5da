"""Network time of the shipped networks, torch against onnxruntime, per part and per frame.

One generated bin frame with ``--parts`` parts and its ground-truth instances. Timed, per
backend and thread count (torch's intra-op threads / the onnxruntime session's):

- ``estimator``: ``run_network`` on the crops (per part: one crop; per frame: all crops as
  one batch), the learned estimator of ``--estimator``;
- ``refiner``: the learned refiner's ``refine_tensors`` (2 iterations) on the same crops;
- ``segmenter``: the centre-voting network's pass on the frame's network input (per frame).

The two backends are called alternately (torch, onnx, torch, ...) so that load from other
processes falls on both alike. Prints median / p95 (ms) and the torch / onnx ratio of the
medians, and writes them as JSON.

    python benchmarks/onnx_speed.py --threads 1 2 --reps 40 --out onnx_speed.json
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from datetime import datetime, timezone

import numpy as np
import torch
from tqdm import tqdm


def stats(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms)
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "n": int(a.size)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--estimator", default="pixelfusion-rgbd", help="learned crop estimator (with shipped refiner)")
    ap.add_argument("--segmenter", default="centervote-rgbd")
    ap.add_argument("--parts", type=int, default=6)
    ap.add_argument("--seed", type=int, default=3, help="seed of the generated frame")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--reps", type=int, default=40, help="timed calls per backend and case")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--out", default=None, help="JSON output file")
    args = ap.parse_args(argv)

    from cellpose6d import registry
    from cellpose6d.data.bop import gt_instances
    from cellpose6d.data.synth.config import SynthConfig
    from cellpose6d.data.synth.generator import iter_synth_frames
    from cellpose6d.estimate.crops import collate
    from cellpose6d.objects.library import load_builtin
    from cellpose6d.segment.centervote import network_input, resize_frame

    lib = load_builtin(with_grasps=False)
    s = next(iter(iter_synth_frames(lib, n_frames=1, seed=args.seed,
                                    config=SynthConfig(min_parts=args.parts, max_parts=args.parts))))
    given, _ = gt_instances(s, lib, min_px=100)
    frame = s.frame
    results: dict = {"date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "estimator": args.estimator,
                     "segmenter": args.segmenter, "parts": len(given), "machine": f"{os.cpu_count()}-core CPU",
                     "load_average_start": os.getloadavg(), "cases": {}}
    for n in args.threads:
        torch.set_num_threads(n)
        est = {b: registry.create("estimator", args.estimator, num_threads=n, backend=b) for b in ("torch", "onnx")}
        ref = {b: registry.create("refiner", "learned", base=args.estimator, num_threads=n, backend=b)
               for b in ("torch", "onnx")}
        seg = {b: registry.create("segmenter", args.segmenter, threads=n, backend=b) for b in ("torch", "onnx")}
        e0 = est["torch"]
        crops = [(e0.crop_instance(frame, g), g) for g in given]
        crops = [(c, g) for c, g in crops if not isinstance(c, str)]
        full = collate([c for c, _ in crops], [e0.obj_index[g.obj_ids[0]] for _, g in crops])
        one = collate([crops[0][0]], [e0.obj_index[crops[0][1].obj_ids[0]]])
        emb = {k: e0.run_network(b)["emb"] for k, b in (("part", one), ("frame", full))}
        rgb, depth, K = resize_frame(frame, seg["torch"].input_size)
        x = torch.from_numpy(network_input(rgb, depth, K, seg["torch"].modality)[0])[None]

        def T_init(b):
            T = np.tile(np.eye(4), (b["img"].shape[0], 1, 1))
            T[:, :3, 3] = b["centroid"].numpy()
            return T

        def refine(r, b, e):
            return lambda: r.refine_tensors(b["points"], b["centroid"], e, b["obj_idx"], T_init(b))

        calls = {
            ("estimator", "part"): {k: (lambda e=e: e.run_network(one)) for k, e in est.items()},
            ("estimator", "frame"): {k: (lambda e=e: e.run_network(full)) for k, e in est.items()},
            ("refiner", "part"): {k: refine(r, one, emb["part"]) for k, r in ref.items()},
            ("refiner", "frame"): {k: refine(r, full, emb["frame"]) for k, r in ref.items()},
            ("segmenter", "frame"): {"torch": lambda: seg["torch"].net(x), "onnx": lambda: seg["onnx"].onnx(x)},
        }
        for (part, scope), fns in tqdm(calls.items(), desc=f"{n} thread(s)", file=sys.stderr):
            times: dict[str, list[float]] = {"torch": [], "onnx": []}
            with torch.inference_mode():
                for i in range(args.warmup + args.reps):
                    for b in ("torch", "onnx"):
                        t0 = time.perf_counter()
                        fns[b]()
                        if i >= args.warmup:
                            times[b].append((time.perf_counter() - t0) * 1e3)
            st = {b: stats(v) for b, v in times.items()}
            st["ratio"] = st["torch"]["median"] / st["onnx"]["median"]
            results["cases"][f"{part}/{scope}/threads={n}"] = st
    results["load_average_end"] = os.getloadavg()
    print(f"load average (1, 5, 15 min) at start {results['load_average_start']}, at end {results['load_average_end']}")
    for k, v in results["cases"].items():
        print(f"{k:32s} torch {v['torch']['median']:8.2f} / {v['torch']['p95']:8.2f} ms   "
              f"onnx {v['onnx']['median']:8.2f} / {v['onnx']['p95']:8.2f} ms   torch/onnx {v['ratio']:.2f}")
    for n in args.threads:
        tot = {b: sum(results["cases"][f"{p}/frame/threads={n}"][b]["median"]
                      for p in ("estimator", "refiner", "segmenter")) for b in ("torch", "onnx")}
        results["cases"][f"all networks/frame/threads={n}"] = {"torch_median_sum": tot["torch"],
                                                               "onnx_median_sum": tot["onnx"],
                                                               "ratio": tot["torch"] / tot["onnx"]}
        print(f"all networks per frame, {n} thread(s): torch {tot['torch']:.1f} ms, onnx {tot['onnx']:.1f} ms, "
              f"torch/onnx {tot['torch'] / tot['onnx']:.2f}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())

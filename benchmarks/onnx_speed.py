"""Network time of the shipped networks, torch against onnxruntime, per part and per frame.

One generated bin frame with ``--parts`` parts and its ground-truth instances. Timed, per
backend and thread count (torch's intra-op threads / the onnxruntime session's):

- ``estimator``: ``run_network`` on the crops (per part: one crop; per frame: all crops as
  one batch), each learned estimator of ``--estimator``;
- ``refiner``: the learned refiner's ``refine_tensors`` (2 iterations) on the same crops, for
  each of those estimators with a shipped refiner (``{estimator}-refiner.pt``);
- ``segmenter``: the centre-voting network's pass on the frame's network input (per frame;
  ``--segmenter none``: not timed).

The two backends are called alternately (torch, onnx, torch, ...) so that load from other
processes falls on both alike. Prints median / p95 (ms), the torch / onnx ratio of the
medians and, per estimator, the largest difference of its outputs between the backends on
the frame's crops; writes them as JSON.

    python benchmarks/onnx_speed.py --threads 1 2 --reps 40 --out onnx_speed.json
    python benchmarks/onnx_speed.py --estimator dmg6d-depth gfanet-rgbd --segmenter none --threads 1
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


def output_differences(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> dict[str, float]:
    """Largest |a - b| of each floating-point output the two backends share (NaN fields skipped)."""
    return {k: float((a[k] - b[k]).abs().max()) for k in a
            if k in b and a[k].is_floating_point() and bool(torch.isfinite(a[k]).all())}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--estimator", nargs="+", default=["pixelfusion-rgbd"],
                    help="learned crop estimators (their shipped refiners are timed too)")
    ap.add_argument("--segmenter", default="centervote-rgbd", help="centre-voting segmenter, or none")
    ap.add_argument("--parts", type=int, default=6)
    ap.add_argument("--seed", type=int, default=3, help="seed of the generated frame")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--reps", type=int, default=40, help="timed calls per backend and case")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--out", default=None, help="JSON output file")
    args = ap.parse_args(argv)

    from cellpose6d import registry
    from cellpose6d.config import WEIGHTS_DIR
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
    segmenter = None if args.segmenter == "none" else args.segmenter
    results: dict = {"date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "estimators": args.estimator,
                     "segmenter": segmenter, "parts": len(given), "machine": f"{os.cpu_count()}-core CPU",
                     "load_average_start": os.getloadavg(), "cases": {}, "max_abs_diff": {}}
    with_refiner = [e for e in args.estimator if (WEIGHTS_DIR / f"{e}-refiner.pt").is_file()]
    for n in args.threads:
        torch.set_num_threads(n)
        calls: dict[tuple[str, str], dict] = {}
        for name in args.estimator:
            est = {b: registry.create("estimator", name, num_threads=n, backend=b) for b in ("torch", "onnx")}
            e0 = est["torch"]
            crops = [(e0.crop_instance(frame, g), g) for g in given]
            crops = [(c, g) for c, g in crops if not isinstance(c, str)]
            full = collate([c for c, _ in crops], [e0.obj_index[g.obj_ids[0]] for _, g in crops])
            one = collate([crops[0][0]], [e0.obj_index[crops[0][1].obj_ids[0]]])
            out = {b: e.run_network(full) for b, e in est.items()}
            results["max_abs_diff"][f"{name}/threads={n}"] = output_differences(out["torch"], out["onnx"])
            calls[(f"{name} estimator", "part")] = {k: (lambda e=e: e.run_network(one)) for k, e in est.items()}
            calls[(f"{name} estimator", "frame")] = {k: (lambda e=e: e.run_network(full)) for k, e in est.items()}
            if name not in with_refiner:
                continue
            ref = {b: registry.create("refiner", "learned", base=name, num_threads=n, backend=b)
                   for b in ("torch", "onnx")}
            emb = {"part": e0.run_network(one)["emb"], "frame": out["torch"]["emb"]}

            def T_init(b):
                T = np.tile(np.eye(4), (b["img"].shape[0], 1, 1))
                T[:, :3, 3] = b["centroid"].numpy()
                return T

            def refine(r, b, e):
                return lambda: r.refine_tensors(b["points"], b["centroid"], e, b["obj_idx"], T_init(b))

            calls[(f"{name} refiner", "part")] = {k: refine(r, one, emb["part"]) for k, r in ref.items()}
            calls[(f"{name} refiner", "frame")] = {k: refine(r, full, emb["frame"]) for k, r in ref.items()}
        if segmenter is not None:
            seg = {b: registry.create("segmenter", segmenter, threads=n, backend=b) for b in ("torch", "onnx")}
            rgb, depth, K = resize_frame(frame, seg["torch"].input_size)
            x = torch.from_numpy(network_input(rgb, depth, K, seg["torch"].modality)[0])[None]
            calls[(f"{segmenter} segmenter", "frame")] = {"torch": lambda: seg["torch"].net(x),
                                                          "onnx": lambda: seg["onnx"].onnx(x)}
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
        print(f"{k:44s} torch {v['torch']['median']:8.2f} / {v['torch']['p95']:8.2f} ms   "
              f"onnx {v['onnx']['median']:8.2f} / {v['onnx']['p95']:8.2f} ms   torch/onnx {v['ratio']:.2f}")
    for k, d in results["max_abs_diff"].items():
        print(f"largest |torch - onnx| of {k}: " + ", ".join(f"{o} {v:.1e}" for o, v in d.items()))
    for n in args.threads:
        for name in with_refiner if segmenter is not None else []:
            parts = (f"{name} estimator", f"{name} refiner", f"{segmenter} segmenter")
            tot = {b: sum(results["cases"][f"{p}/frame/threads={n}"][b]["median"] for p in parts)
                   for b in ("torch", "onnx")}
            results["cases"][f"all networks ({name})/frame/threads={n}"] = {
                "torch_median_sum": tot["torch"], "onnx_median_sum": tot["onnx"], "ratio": tot["torch"] / tot["onnx"]}
            print(f"all networks per frame ({name}, its refiner, {segmenter}), {n} thread(s): torch {tot['torch']:.1f} "
                  f"ms, onnx {tot['onnx']:.1f} ms, torch/onnx {tot['torch'] / tot['onnx']:.2f}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Latency of the pixel-wise fusion estimator (PixelFusionNet, default sizes) and the learned refiner.

Per object = one frame's batch time / objects in the frame. Medians and p95 over repeats,
network-only (crops prepared) and end-to-end ``estimate()`` / ``refine()`` (crop building
included), for 1 and 5 objects per frame, with the chosen thread count. Untrained weights
(latency does not depend on the values).

    python benchmarks/learned_latency.py [--threads 2] [--repeats 30] [--modality rgbd]
"""
from __future__ import annotations

import argparse
import resource
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch


def _stats(ts: list[float]) -> tuple[float, float]:
    a = np.asarray(ts) * 1e3
    return float(np.median(a)), float(np.percentile(a, 95))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--modality", default="rgbd", choices=["rgbd", "depth"])
    ap.add_argument("--crop-size", type=int, default=64)
    ap.add_argument("--num-points", type=int, default=256)
    ap.add_argument("--objects-per-frame", type=int, nargs="+", default=[1, 5])
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from cellpose6d.estimate.crops import CropConfig, collate
    from cellpose6d.estimate.pixelfusion import PixelFusionEstimator, PixelFusionNet
    from cellpose6d.geometry.rotations import perturb_pose
    from cellpose6d.refine.learned import LearnedRefiner, PoseRefineNet
    from cellpose6d.train.loop import ObjectTensors
    from cellpose6d.train.toy import toy_library, toy_samples
    from cellpose6d.types import Hypothesis, Instance

    lib = toy_library()
    crop = CropConfig(crop_size=args.crop_size, num_points=args.num_points, depth_window_m=0.1)
    # Both toy parts lack symmetries, so every instance takes the correspondence (Kabsch) path, as the
    # built-in L bracket does: the slower of the two output paths is the one timed.
    kw = {"num_objects": 8, "num_points": crop.num_points, "crop_size": crop.crop_size, "coord_objects": [0, 1]}
    net = PixelFusionNet(**kw)
    names = lib.names + [f"pad{i}" for i in range(6)]   # 8 output groups, like the built-in set
    meta = {"objects": names, "diameters": [m.diameter for m in lib] + [None] * 6, "crop": asdict(crop), "key": "bench"}
    est = PixelFusionEstimator(modality=args.modality, net=net, meta=meta, num_threads=args.threads, fuse=True)
    rnet = PoseRefineNet(8, net.emb_dim)
    pts = ObjectTensors.from_models(list(lib)).points[:, :500]
    rnet.set_model_points(torch.cat([pts, pts[:1].expand(6, -1, -1)]))
    ref = LearnedRefiner(net=rnet, estimator=est, meta={"objects": names}, num_threads=args.threads)
    print(f"command: python {' '.join(sys.argv)}")
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, crop {crop.crop_size}px, "
          f"{crop.num_points} points, estimator params {sum(p.numel() for p in net.parameters()) / 1e6:.2f} M, "
          f"refiner params {sum(p.numel() for p in rnet.parameters()) / 1e6:.2f} M")

    samples = toy_samples(lib, 40, seed=123, max_objects=2)
    insts_all = []
    for s in samples:
        for k, g in enumerate(s.gt):
            insts_all.append((s.frame, Instance(g.mask_visib, [lib[g.obj_id].name], instance_id=k), g))
    rng = np.random.default_rng(0)
    for n_obj in args.objects_per_frame:
        # A "frame" of n objects: instances from one toy frame repeated to n (same frame, same crops cost).
        frame, _, _ = insts_all[0]
        group = [i for i in insts_all if i[0] is frame]
        insts = [Instance(group[j % len(group)][1].mask, group[j % len(group)][1].obj_ids, instance_id=j)
                 for j in range(n_obj)]
        crops = [est.crop_instance(frame, i) for i in insts]
        batch = collate(crops, [est.obj_index[i.obj_ids[0]] for i in insts])
        t_net, t_est, t_crop, t_ref = [], [], [], {1: [], 2: [], 4: []}
        for r in range(args.repeats + 3):
            t0 = time.perf_counter()
            out = est.run_network(batch)
            t1 = time.perf_counter()
            hyps = est.estimate(frame, insts, lib)
            t2 = time.perf_counter()
            _ = [est.crop_instance(frame, i) for i in insts]
            t3 = time.perf_counter()
            if r >= 3:
                t_net.append((t1 - t0) / n_obj)
                t_est.append((t2 - t1) / n_obj)
                t_crop.append((t3 - t2) / n_obj)
            for M in (1, 2, 4):
                ref.iterations = M
                h_in = [Hypothesis(h.obj_id, perturb_pose(h.T_cam_obj, 0.1, 0.005, rng), h.score, h.instance_id,
                                   extras=h.extras, crop=h.crop) for h in hyps]
                t4 = time.perf_counter()
                ref.refine(frame, insts, h_in, lib)
                if r >= 3:
                    t_ref[M].append((time.perf_counter() - t4) / n_obj)
        print(f"\n{n_obj} object(s) per frame ({args.modality}), per object, median / p95 ms:")
        print(f"  network forward         {_stats(t_net)[0]:7.2f} / {_stats(t_net)[1]:7.2f}")
        print(f"  crop building           {_stats(t_crop)[0]:7.2f} / {_stats(t_crop)[1]:7.2f}")
        print(f"  estimate() end to end   {_stats(t_est)[0]:7.2f} / {_stats(t_est)[1]:7.2f}")
        for M in (1, 2, 4):
            print(f"  refine() M={M} (cached features) {_stats(t_ref[M])[0]:7.2f} / {_stats(t_ref[M])[1]:7.2f}"
                  f"   -> per iteration {_stats(t_ref[M])[0] / M:6.2f}")
    print(f"\npeak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Latency of the C/G-AF crop network per object on the CPU.

Usage: python benchmarks/cgaf_latency.py [--threads 2] [--runs 50] [--breakdown]

For each configuration (crop size S, points N) prints the median / p95 wall time of one
forward pass under torch.inference_mode for one object (B=1) and per object in a batch of 5
(one frame with 5 parts), for the training-form network and for the fused inference copy the
estimator runs (``CGAFNet.fused_for_inference``); with --breakdown the median of each paper
part. The 1-minute load average is printed: on a shared machine other processes inflate the
numbers.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
import torch

from cellpose6d.estimate.cgaf import CGAFNet
from cellpose6d.nn.edgeconv import knn_graph


def timed(fn, runs: int, warmup: int = 5) -> tuple[float, float, float]:
    """(median wall, p95 wall, median process CPU) time of fn() in ms. With one thread the CPU
    time is what the call costs when the machine is not shared."""
    for _ in range(warmup):
        fn()
    ts, cs = [], []
    for _ in range(runs):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    ts = np.asarray(ts) * 1e3
    return float(np.median(ts)), float(np.percentile(ts, 95)), float(np.median(cs) * 1e3)


def inputs(S: int, N: int, B: int = 1, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    img = torch.randn(B, 3, S, S, generator=g)
    pts = torch.randn(B, N, 3, generator=g) * 0.03
    choose = torch.randint(0, S * S, (B, N), generator=g)
    obj = torch.zeros(B, dtype=torch.int64)
    return img, pts, choose, obj


def breakdown(net: CGAFNet, S: int, N: int, runs: int) -> None:
    img, pts, choose, obj = inputs(S, N)
    p = pts * net.point_scale
    geo, idx = net.geometry(p)
    nodes = torch.cat([net.color.sample(img, choose), geo], -1)
    att = net.fusion(nodes, idx)
    emb = torch.cat([nodes, att, net.global_feat(att).unsqueeze(1).expand(-1, N, -1)], -1)
    parts = {
        "ColorEncoder (ResNet-18 + 4 up)": lambda: net.color.sample(img, choose),
        "knn_graph (k=10)": lambda: knn_graph(p, net.k),
        "EdgeConvGeometry (incl. kNN)": lambda: net.geometry(p),
        "GraphAttentionFusion": lambda: net.fusion(nodes, idx),
        "GlobalFeature": lambda: net.global_feat(att),
        "PoseHeads": lambda: net.heads(emb, obj),
    }
    for name, fn in parts.items():
        med, _, cpu = timed(fn, runs)
        print(f"    {name:32s} {med:6.2f} ms (CPU {cpu:6.2f} ms)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--objects", type=int, default=7, help="objects with output heads (built-in parts: 7)")
    ap.add_argument("--breakdown", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print("command:", " ".join([os.path.relpath(sys.executable), *sys.argv]))
    print(f"torch {torch.__version__}, threads={torch.get_num_threads()}, runs={args.runs}, "
          f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    with torch.inference_mode():
        for S, N in [(64, 256), (64, 500), (80, 500)]:
            # object 0 (every input's) is posed by correspondences, as the built-in L bracket: the slower path
            net = CGAFNet(args.objects, N, S, coord_objects=[0]).eval()
            fused = net.fused_for_inference()
            print(f"S={S} N={N} ({sum(p.numel() for p in net.parameters()) / 1e6:.2f} M params, "
                  f"emb D={net.emb_dim})")
            for label, m in (("training form", net), ("fused (estimator)", fused)):
                x1 = inputs(S, N, 1)
                x5 = inputs(S, N, 5)
                med1, p95_1, cpu1 = timed(lambda: m(*x1), args.runs)
                med5, p95_5, cpu5 = timed(lambda: m(*x5), max(5, args.runs // 2))
                print(f"  {label:18s} B=1: median {med1:6.2f} ms, p95 {p95_1:6.2f} ms, CPU {cpu1:6.2f} ms | "
                      f"B=5 per object: median {med5 / 5:6.2f} ms, p95 {p95_5 / 5:6.2f} ms, CPU {cpu5 / 5:6.2f} ms")
            if args.breakdown:
                breakdown(fused, S, N, args.runs)
    print(f"load average at the end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

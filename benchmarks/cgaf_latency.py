"""Latency of the C/G-AF crop network (seed 002) for one object on the CPU.

Usage: python benchmarks/cgaf_latency.py [--threads 2] [--runs 50] [--breakdown]
Prints the median / p95 forward time per configuration (crop size S, points N, batch B=1)
under torch.inference_mode, and with --breakdown the median of each paper part.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from cellpose6d.estimate.cgaf import CGAFNet
from cellpose6d.nn.edgeconv import knn_graph


def timed(fn, runs: int, warmup: int = 5) -> tuple[float, float]:
    """(median, p95) wall time of fn() in ms."""
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    ts = np.asarray(ts) * 1e3
    return float(np.median(ts)), float(np.percentile(ts, 95))


def inputs(S: int, N: int, B: int = 1, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    img = torch.randn(B, 3, S, S, generator=g)
    pts = torch.randn(B, N, 3, generator=g) * 0.03
    choose = torch.randint(0, S * S, (B, N), generator=g)
    obj = torch.zeros(B, dtype=torch.int64)
    return img, pts, choose, obj


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--objects", type=int, default=7)
    ap.add_argument("--breakdown", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print("command:", " ".join([sys.executable, *sys.argv]))
    print(f"torch {torch.__version__}, threads={torch.get_num_threads()}, runs={args.runs}")
    for S, N in [(64, 256), (64, 500), (80, 500)]:
        net = CGAFNet(args.objects, N, S).eval()
        img, pts, choose, obj = inputs(S, N)
        with torch.inference_mode():
            med, p95 = timed(lambda: net(img, pts, choose, obj), args.runs)
            print(f"S={S} N={N} B=1: training-form forward median {med:.2f} ms, p95 {p95:.2f} ms "
                  f"({sum(p.numel() for p in net.parameters()) / 1e6:.2f} M params)")
            fused = net.fused_for_inference()
            med, p95 = timed(lambda: fused(img, pts, choose, obj), args.runs)
            print(f"S={S} N={N} B=1: fused_for_inference forward median {med:.2f} ms, p95 {p95:.2f} ms")
            net = fused
            if args.breakdown:
                p = pts * net.point_scale
                geo, idx = net.geometry(p)
                nodes = torch.cat([net.color.sample(img, choose), geo], -1)
                att = net.fusion(nodes, idx)
                emb = torch.cat([nodes, att, net.global_feat(att).unsqueeze(1).expand(-1, N, -1)], -1)
                parts = {
                    "ColorEncoder.sample": lambda: net.color.sample(img, choose),
                    "knn_graph": lambda: knn_graph(p, net.k),
                    "EdgeConvGeometry (incl. kNN)": lambda: net.geometry(p),
                    "GraphAttentionFusion": lambda: net.fusion(nodes, idx),
                    "GlobalFeature": lambda: net.global_feat(att),
                    "PoseHeads": lambda: net.heads(emb, obj),
                }
                for name, fn in parts.items():
                    print(f"    {name:30s} {timed(fn, args.runs)[0]:.2f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

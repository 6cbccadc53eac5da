"""Soak: many ``Pipeline.run`` calls on one generated frame; resident memory (RSS) after a
warm-up, its growth and its slope per call, and whether the results stay bitwise the same.
Writes the RSS curve as a PNG.

    python benchmarks/soak.py [--calls 10000] [--warmup 50] [--parts 6] [--config product|classical]
        [--masks gt|auto] [--out docs/figures/soak_rss.png] [--json result.json]
"""
from __future__ import annotations

import argparse
import gc
import json
import os
import sys
import time
from pathlib import Path

import numpy as np


def rss_mb() -> float:
    """Current resident set size (MB) from /proc/self/statm."""
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def signature(results) -> bytes:
    parts = []
    for r in results:
        parts.append(r.obj_id.encode() + np.asarray(r.T_cam_obj).tobytes() + np.float64(r.score).tobytes()
                     + bytes([r.grasp_ready]) + b"".join(np.asarray(g.T_cam_tcp).tobytes() for g in r.grasps))
    return b"|".join(parts)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--calls", type=int, default=10_000)
    ap.add_argument("--warmup", type=int, default=50, help="calls before the reference RSS is taken")
    ap.add_argument("--parts", type=int, default=6)
    ap.add_argument("--config", choices=["product", "classical"], default="product")
    ap.add_argument("--masks", choices=["gt", "auto"], default="gt")
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--every", type=int, default=10, help="sample RSS every N calls")
    ap.add_argument("--out", default="docs/figures/soak_rss.png", help="RSS curve (PNG)")
    ap.add_argument("--json", default=None, help="write the figures as JSON")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    import cellpose6d as cp
    from tqdm import tqdm

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from runtime_latency import build

    lib, frame, cell, cfg, given = build(args)
    pipe = cp.Pipeline(lib, cell, cfg, warmup=True)
    ref = None
    differ = 0
    xs, ys = [], []
    rss0 = None
    t0 = time.perf_counter()
    for i in tqdm(range(args.calls), desc="soak", unit="call"):
        sig = signature(pipe(frame, instances=given))
        if ref is None:
            ref = sig
        differ += sig != ref
        if i + 1 == args.warmup:
            gc.collect()
            rss0 = rss_mb()
        if (i + 1) % args.every == 0 or i + 1 == args.calls:
            xs.append(i + 1)
            ys.append(rss_mb())
    gc.collect()
    rss_end = rss_mb()
    if rss0 is None:
        rss0 = ys[0]
    after = [(x, y) for x, y in zip(xs, ys) if x >= args.warmup]
    slope_kb = 0.0
    if len(after) >= 2:
        a = np.asarray(after, dtype=float)
        slope_kb = float(np.polyfit(a[:, 0], a[:, 1], 1)[0] * 1024)
    out = {"calls": args.calls, "warmup_calls": args.warmup, "config": args.config, "masks": args.masks,
           "parts": args.parts, "rss_after_warmup_mb": rss0, "rss_end_mb": rss_end,
           "growth_after_warmup_mb": rss_end - rss0, "slope_kb_per_call": slope_kb,
           "results_differing_from_first": int(differ), "wall_s": time.perf_counter() - t0}
    print(json.dumps(out, indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.2), dpi=120)
    ax.plot(xs, ys, lw=1.2)
    ax.axvline(args.warmup, color="0.6", ls="--", lw=0.8, label="end of warm-up")
    ax.set_xlabel("call")
    ax.set_ylabel("RSS (MB)")
    ax.set_title(f"{args.config}, {args.masks} masks, {args.parts} parts: "
                 f"{out['growth_after_warmup_mb']:+.1f} MB after warm-up")
    ax.legend(loc="lower right")
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

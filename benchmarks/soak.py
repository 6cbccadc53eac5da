"""Soak: many ``Pipeline.run`` calls on one generated frame; resident memory (RSS) after a
warm-up, its growth and its slope per call (least squares over the samples after the
warm-up), the process CPU time per call, and whether the results stay bitwise the same.
Writes the RSS curve as a PNG (with the fitted slope) and, with ``--json``, the figures and
every sample. ``--trace N`` also lists the N Python allocation sites (tracemalloc: numpy
arrays included, C++ allocations of Open3D / fcl not) that grew most after the warm-up.

    python benchmarks/soak.py [--calls 10000] [--warmup 50] [--parts 6] [--config product|fast|classical]
        [--stage pipeline|collide]
        [--masks gt|auto] [--every 10] [--save-every 500] [--trace 10] [--out docs/figures/soak_rss.png]
        [--json result.json]

The JSON is also written every ``--save-every`` calls, so a run stopped early leaves its
samples (``--plot JSON`` draws them).
"""
from __future__ import annotations

import argparse
import gc
import json
import os
import sys
import time
import tracemalloc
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


def report(args, xs, ys, rss0, done: int, differ: int, t0: float, c0: float, grew: list, plot: bool = True) -> dict:
    """The figures after ``done`` calls; writes the JSON (``--json``) and, with ``plot``, the PNG."""
    rss_now = ys[-1] if ys else rss_mb()
    if rss0 is None:
        rss0 = ys[0] if ys else rss_now
    after = [(x, y) for x, y in zip(xs, ys) if x >= args.warmup]
    slope_kb = 0.0
    if len(after) >= 2:
        a = np.asarray(after, dtype=float)
        slope_kb = float(np.polyfit(a[:, 0], a[:, 1], 1)[0] * 1024)
    out = {"calls": done, "calls_planned": args.calls, "warmup_calls": args.warmup, "config": args.config,
           "masks": args.masks, "parts": args.parts, "threads": args.threads, "rss_after_warmup_mb": rss0,
           "rss_end_mb": rss_now, "growth_after_warmup_mb": rss_now - rss0,
           "rss_max_after_warmup_mb": max([y for _, y in after], default=rss_now), "slope_kb_per_call": slope_kb,
           "results_differing_from_first": int(differ), "wall_s": time.perf_counter() - t0,
           "cpu_ms_per_call": (time.process_time() - c0) * 1e3 / max(1, done), "loadavg": os.getloadavg()[0],
           "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "trace": grew,
           "samples": {"call": xs, "rss_mb": ys}}
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    if plot:
        plot_rss(out, args.out)
    return out


def plot_rss(out: dict, path: str) -> None:
    """The RSS curve of a report (``out``) with its fitted slope, as a PNG."""
    import matplotlib.pyplot as plt

    xs, ys = out["samples"]["call"], out["samples"]["rss_mb"]
    after = [(x, y) for x, y in zip(xs, ys) if x >= out["warmup_calls"]]
    fit = np.polyfit(*np.asarray(after, dtype=float).T, 1) if len(after) >= 2 else None
    slope_kb = out["slope_kb_per_call"]

    fig, ax = plt.subplots(figsize=(6, 3.2), dpi=120)
    ax.plot(xs, ys, lw=1.2, label="RSS")
    if fit is not None:
        a = np.asarray(after, dtype=float)
        ax.plot(a[:, 0], np.polyval(fit, a[:, 0]), color="C3", lw=0.8, ls=":", label=f"fit: {slope_kb:+.2f} KB per call")
    ax.axvline(out["warmup_calls"], color="0.6", ls="--", lw=0.8, label="end of warm-up")
    ax.set_xlabel("call")
    ax.set_ylabel("RSS (MB)")
    ax.set_title(f"{out['config']}, {out['masks']} masks, {out['parts']} parts, {out['calls']} calls: "
                 f"{out['growth_after_warmup_mb']:+.1f} MB after warm-up", fontsize=9)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def collide_call(args, pipe):
    """A call of the collision / grasp check alone on the generated frame's true poses."""
    from cellpose6d.data.bop import gt_instances
    from cellpose6d.data.synth.config import SynthConfig
    from cellpose6d.data.synth.generator import iter_synth_frames
    from cellpose6d.types import Hypothesis, VerifyScores

    s = next(iter(iter_synth_frames(pipe.library, n_frames=1, seed=args.seed,
                                    config=SynthConfig(min_parts=args.parts, max_parts=args.parts))))
    insts, gts = gt_instances(s, pipe.library, min_px=100)
    chosen = [(Hypothesis(i.obj_ids[0], g.T_cam_obj, 1.0, i.instance_id), VerifyScores(score=1.0))
              for i, g in zip(insts, gts)]
    return lambda: pipe.collide(s.frame, insts, chosen)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--calls", type=int, default=10_000)
    ap.add_argument("--warmup", type=int, default=50, help="calls before the reference RSS is taken")
    ap.add_argument("--parts", type=int, default=6)
    ap.add_argument("--config", choices=["product", "fast", "classical"], default="product")
    ap.add_argument("--masks", choices=["gt", "auto"], default="gt")
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--every", type=int, default=10, help="sample RSS every N calls")
    ap.add_argument("--save-every", type=int, default=500,
                    help="also write the JSON every N calls (the PNG only at the end: drawing mid-run adds to the RSS)")
    ap.add_argument("--plot", default=None, metavar="JSON", help="only draw --out from a saved --json (e.g. of a stopped run)")
    ap.add_argument("--out", default="docs/figures/soak_rss.png", help="RSS curve (PNG)")
    ap.add_argument("--json", default=None, help="write the figures and the RSS samples as JSON")
    ap.add_argument("--trace", type=int, default=0, help="list the N allocation sites that grew most (tracemalloc)")
    ap.add_argument("--stage", choices=["pipeline", "collide"], default="pipeline",
                    help="what each call runs: Pipeline.run, or only its collision / grasp check of the true poses")
    args = ap.parse_args()
    if args.plot:
        plot_rss(json.loads(Path(args.plot).read_text()), args.out)
        return 0
    import matplotlib
    import torch

    matplotlib.use("Agg")
    import matplotlib.pyplot  # noqa: F401 (imported before the reference RSS, not mid-run)

    torch.set_num_threads(args.threads)
    import cellpose6d as cp
    from tqdm import tqdm

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from runtime_latency import build

    lib, frame, cell, cfg, given = build(args)
    pipe = cp.Pipeline(lib, cell, cfg, warmup=args.stage == "pipeline")
    call = lambda: pipe(frame, instances=given)  # noqa: E731
    if args.stage == "collide":
        call = collide_call(args, pipe)
    ref = None
    differ = 0
    xs, ys = [], []
    rss0 = None
    snap0 = None
    t0, c0 = time.perf_counter(), time.process_time()
    for i in tqdm(range(args.calls), desc="soak", unit="call"):
        sig = signature(call())
        if ref is None:
            ref = sig
        differ += sig != ref
        if i + 1 == args.warmup:
            gc.collect()
            rss0 = rss_mb()
            if args.trace:
                tracemalloc.start(8)
                snap0 = tracemalloc.take_snapshot()
        if (i + 1) % args.every == 0 or i + 1 == args.calls:
            xs.append(i + 1)
            ys.append(rss_mb())
        if (i + 1) % args.save_every == 0 and i + 1 < args.calls:
            report(args, xs, ys, rss0, i + 1, differ, t0, c0, [], plot=False)
    gc.collect()
    ys[-1] = rss_mb()
    grew = []
    if snap0 is not None:
        for st in tracemalloc.take_snapshot().compare_to(snap0, "traceback")[: args.trace]:
            grew.append({"kb": st.size_diff / 1024, "count": st.count_diff, "where": st.traceback.format()[-6:]})
        tracemalloc.stop()
    out = report(args, xs, ys, rss0, args.calls, differ, t0, c0, grew)
    print(json.dumps({k: v for k, v in out.items() if k not in ("samples", "trace")}, indent=1))
    for g in grew:
        print(f"{g['kb']:+9.1f} KB in {g['count']:+d} blocks:\n    " + "\n    ".join(g["where"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Per-frame latency of the call a cell controller makes: ``Pipeline.run`` on one generated
bin frame, median / p95 per frame and per stage (wall, and process CPU time), the first call of a fresh Pipeline (cold
caches) against the first call after ``warmup()`` and the warm calls.

Wall time depends on what else runs on the machine: the load average at start and end is
printed with the figures; ``cpu`` is the process CPU time per call (all threads).

    python benchmarks/runtime_latency.py [--config product|fast|classical] [--masks gt|auto]
        [--parts 6] [--calls 100] [--threads 2] [--budgets 50 100 200] [--profile 25] [--out result.json]
        [--max-free-grasps N] [--set '{"prune_classes": false}']
"""
from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import pstats
import sys
import time
from pathlib import Path

import numpy as np


def _stats(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs, dtype=float)
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "min": float(a.min())}


def build(args, library=None):
    import cellpose6d as cp
    from cellpose6d.cell import default_cell
    from cellpose6d.config import PipelineConfig
    from cellpose6d.data.bop import gt_instances
    from cellpose6d.data.synth.config import SynthConfig
    from cellpose6d.data.synth.generator import iter_synth_frames
    from cellpose6d.objects.library import load_builtin

    lib = library or load_builtin()
    s = next(iter(iter_synth_frames(lib, n_frames=1, seed=args.seed,
                                    config=SynthConfig(min_parts=args.parts, max_parts=args.parts))))
    cell = default_cell().with_camera(s.frame.intrinsics, s.frame.T_base_cam)
    cfg = PipelineConfig.named(args.config)
    if args.masks == "gt":
        cfg = cfg.replace(segmenter="gt")
    cfg = cfg.replace(num_threads=args.threads)
    if getattr(args, "set", None):
        cfg = cfg.replace(**json.loads(args.set))
    if getattr(args, "max_free_grasps", None) is not None:
        cfg = cfg.replace(grasps={**cfg.grasps.model_dump(), "max_free_grasps": args.max_free_grasps})
    given, _ = gt_instances(s, lib, min_px=100)
    return lib, s.frame, cell, cfg, (given if args.masks == "gt" else None)


def cpu_per_stage(pipe) -> dict[str, float]:
    """Wrap ``pipe``'s stage methods to add their process CPU time (ms) to the returned dict
    (``verify`` without the fallback's second opinion, which is ``fallback``)."""
    acc: dict[str, float] = {}

    def wrap(name: str, key: str):
        fn = getattr(pipe, name)

        def timed(*a, **k):
            c0 = time.process_time()
            try:
                return fn(*a, **k)
            finally:
                acc[key] = acc.get(key, 0.0) + (time.process_time() - c0) * 1e3
        setattr(pipe, name, timed)

    for name, key in (("segment", "segment"), ("estimate", "estimate"), ("refine", "refine"),
                      ("verify_and_choose", "verify"), ("_verified_fallback", "fallback"), ("collide", "collide")):
        wrap(name, key)
    return acc


def timed_call(pipe, frame, given):
    w0, c0 = time.perf_counter(), time.process_time()
    res = pipe(frame, instances=given)
    return res, (time.perf_counter() - w0) * 1e3, (time.process_time() - c0) * 1e3


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", choices=["product", "fast", "classical"], default="product")
    ap.add_argument("--masks", choices=["gt", "auto"], default="gt", help="GT instance masks or the config's segmenter")
    ap.add_argument("--parts", type=int, default=6)
    ap.add_argument("--calls", type=int, default=100, help="warm calls")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--max-free-grasps", type=int, default=None,
                    help="set the config's grasps.max_free_grasps (the lazy grasp check)")
    ap.add_argument("--set", default=None, help='further PipelineConfig fields as JSON, e.g. \'{"prune_classes": false}\'')
    ap.add_argument("--profile", type=int, default=0, help="print the top-N functions (cumulative) of the warm calls")
    ap.add_argument("--budgets", type=float, nargs="*", default=[],
                    help="also call with these time_budget_ms: wall time, parts returned, timed_out")
    ap.add_argument("--sort", default="cumulative", help="profile order: cumulative or tottime")
    ap.add_argument("--out", default=None, help="write the figures as JSON")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    import cellpose6d as cp
    from cellpose6d.objects.library import load_builtin

    load0 = os.getloadavg()
    lib, frame, cell, cfg, given = build(args)
    t0 = time.perf_counter()
    pipe = cp.Pipeline(lib, cell, cfg)
    build_ms = (time.perf_counter() - t0) * 1e3
    res, cold_ms, _ = timed_call(pipe, frame, given)
    print(f"{args.config} / {args.masks} masks: {len(res)} parts of {args.parts}; Pipeline() {build_ms:.0f} ms, "
          f"first call (cold caches) {cold_ms:.0f} ms", flush=True)

    # A second Pipeline on fresh model objects (empty per-model caches), warmed up first.
    lib2 = load_builtin()
    _, _, _, _, given2 = build(args, lib2)
    t0 = time.perf_counter()
    pipe2 = cp.Pipeline(lib2, cell, cfg)
    warmup_ms = pipe2.warmup()
    _, first_after_warmup_ms, _ = timed_call(pipe2, frame, given2)
    print(f"Pipeline() + warmup() {(time.perf_counter() - t0) * 1e3 - first_after_warmup_ms:.0f} ms "
          f"(warmup {warmup_ms:.0f}); first call after warmup {first_after_warmup_ms:.0f} ms", flush=True)

    wall, cpu, stages, stages_cpu = [], [], {}, {}
    acc = cpu_per_stage(pipe)
    prof = cProfile.Profile(time.process_time) if args.profile else None  # CPU time: robust to load
    from tqdm import tqdm

    for _ in tqdm(range(args.calls), desc="warm calls", unit="call"):
        if prof:
            prof.enable()
        acc.clear()
        res, w, c = timed_call(pipe, frame, given)
        if "verify" in acc:
            acc["verify"] -= acc.get("fallback", 0.0)
        for k, v in acc.items():
            stages_cpu.setdefault(k, []).append(v)
        if prof:
            prof.disable()
        wall.append(w)
        cpu.append(c)
        for k, v in pipe.last_timings_ms.items():
            stages.setdefault(k, []).append(v)
    load1 = os.getloadavg()
    out = {
        "config": args.config, "masks": args.masks, "parts": args.parts, "found": len(res), "threads": args.threads,
        "calls": args.calls, "estimator": cfg.estimator.name, "refiner": cfg.refiner.name,
        "fallback": None if cfg.fallback_estimator is None else cfg.fallback_estimator.name,
        "pipeline_ms": build_ms, "first_call_cold_ms": cold_ms, "warmup_ms": warmup_ms,
        "first_call_after_warmup_ms": first_after_warmup_ms,
        "frame_wall_ms": _stats(wall), "frame_cpu_ms": _stats(cpu),
        "calls_wall_ms": wall, "calls_cpu_ms": cpu,
        "calls_stage_cpu_ms": {k: v + [0.0] * (args.calls - len(v)) for k, v in stages_cpu.items()},
        "stage_ms": {k: _stats(v) for k, v in stages.items()},
        "stage_cpu_ms": {k: _stats(v + [0.0] * (args.calls - len(v))) for k, v in stages_cpu.items()},
        "per_part_wall_ms": float(np.median(wall)) / max(1, len(res)),
        "loadavg_start": load0[0], "loadavg_end": load1[0], "cpus": os.cpu_count(),
    }
    f = out["frame_wall_ms"]
    print(f"per frame: median {f['median']:.1f} ms, p95 {f['p95']:.1f} ms (cpu median {out['frame_cpu_ms']['median']:.1f} ms); "
          f"per part {out['per_part_wall_ms']:.1f} ms; load average {load0[0]:.1f} -> {load1[0]:.1f}")
    for k, v in out["stage_ms"].items():
        c = out["stage_cpu_ms"].get(k, {"median": 0.0, "p95": 0.0})
        print(f"  {k:<9} median {v['median']:7.1f} ms  p95 {v['p95']:7.1f} ms   cpu median {c['median']:7.1f} ms  "
              f"p95 {c['p95']:7.1f} ms")
    out["budgets"] = []
    for b in args.budgets:
        w0 = time.perf_counter()
        got = pipe(frame, instances=given, time_budget_ms=b)
        w = (time.perf_counter() - w0) * 1e3
        out["budgets"].append({"budget_ms": b, "wall_ms": w, "parts": len(got), "timed_out": pipe.last_timed_out,
                               "grasp_ready": sum(r.grasp_ready for r in got)})
        print(f"  budget {b:7.0f} ms: returned after {w:7.1f} ms with {len(got)} parts "
              f"({sum(r.grasp_ready for r in got)} grasp-ready), timed_out {pipe.last_timed_out}")
    if prof:
        s = io.StringIO()
        pstats.Stats(prof, stream=s).sort_stats(args.sort).print_stats(args.profile)
        print(s.getvalue())
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

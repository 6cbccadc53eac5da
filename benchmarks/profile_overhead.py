"""Profiler overhead: what does ``cellpose6d profile`` cost beyond the pipeline it measures?

For the same frames and combinations, medians over ``--repeats`` rounds (each round runs
every variant once, in turn) of:
  bare      a plain loop over freshly built stages: load frame, segment, estimate, refine
            (every refiner on copies of the same hypotheses); no timing, no metrics, no records
  profiler  ``run_profile`` (serial, report writing off) once per ``--metric-workers`` count N:
            N = 0 computes the metrics in the pipeline's process, N >= 1 in N worker processes
            while the pipeline runs the next frame. Split into its recorded pipeline stage time,
            metric time (ADD/ADD-S/MSSD/MSPD, VSD renders; in a worker: overlapped), the time
            the pipeline process waited for worker results, and the rest (instrumentation /
            copying / records / cache writes)

Printed per N: profiler wall vs bare wall, the instrumentation share = rest / frames wall, and
the non-pipeline share = (profiler wall - recorded stages) / profiler wall with profiler wall
= frames + loading + waiting for metric workers (summary.json ``overhead.overhead_frac``).

    python benchmarks/profile_overhead.py --dataset ../shared/data/ycbv --max-frames 6 --metric-workers 0,1
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from _data import YCBV as DEFAULT_DATA  # noqa: E402


def bare_loop(stages, ds, frames: list[int]) -> float:
    """Seconds for the pipeline's stages alone on ``frames`` (the profiler's Pipeline and stage
    objects, in the profiler's order, without its bookkeeping and metrics)."""
    from cellpose6d.data.bop import gt_instances
    from cellpose6d.eval.profiling.frame import copy_hyps

    cfg = stages.cfg
    t0 = time.perf_counter()
    for f in frames:
        s = ds[f]
        given, _ = gt_instances(s, stages.library, min_px=cfg.min_mask_px)
        insts = stages.pipeline.segment(s.frame, given)
        for est_spec in cfg.estimators:
            hyps = stages.pipeline_for(est_spec.label).estimate(s.frame, insts)
            for key in stages.refiners:
                pipe = stages.pipeline_for(est_spec.label, key)
                pipe.verify_and_choose(s.frame, insts, pipe.refine(s.frame, insts, copy_hyps(hyps)))
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", default=str(DEFAULT_DATA))
    ap.add_argument("--objects", default=None, help="default: DATASET/models")
    ap.add_argument("--estimators", default="fpfh")
    ap.add_argument("--refiners", default="none,icp-p2l,kiss")
    ap.add_argument("--max-frames", type=int, default=6)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-bop", action="store_true", help="profile without VSD/MSSD/MSPD")
    ap.add_argument("--vsd-stride", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1, help="pipeline torch threads (profile --threads)")
    ap.add_argument("--metric-workers", default="0,1",
                    help="comma-separated metric worker counts to profile with (default 0,1)")
    a = ap.parse_args(argv)
    workers = [int(x) for x in a.metric_workers.split(",") if x.strip()]
    if not Path(a.dataset).is_dir():
        print(f"dataset {a.dataset} not found; pass --dataset (a BOP folder)", file=sys.stderr)
        return 2
    import dataclasses

    from cellpose6d.data.bop import BopDataset
    from cellpose6d.eval.profiling.run import run_profile, select_frames
    from cellpose6d.eval.profiling.spec import ProfileConfig
    from cellpose6d.eval.profiling.stages import Stages
    from cellpose6d.eval.report import overhead

    cfg = ProfileConfig(dataset=a.dataset, objects=a.objects or str(Path(a.dataset) / "models"),
                        estimators=a.estimators.split(","), refiners=a.refiners.split(","),
                        max_frames=a.max_frames, bop_metrics=not a.no_bop, vsd_stride=a.vsd_stride,
                        num_threads=a.threads)
    ds = BopDataset(cfg.dataset)
    frames = select_frames(len(ds), cfg.max_frames)
    bare_loop(Stages(cfg), ds, frames[:1])  # imports and one-time library loading out of the way
    bare: list[float] = []
    res = {n: {k: [] for k in ("wall", "frames", "stage", "metrics", "wait", "rest", "load")} for n in workers}
    for r in range(a.repeats):
        # fresh stages each time, as run_profile builds them: all start with cold model caches
        bare.append(bare_loop(Stages(cfg), ds, frames))
        for n in workers:
            with tempfile.TemporaryDirectory() as tmp:
                run = run_profile(dataclasses.replace(cfg, metric_workers=n), tmp, write_report=False,
                                  progress=False)
            ov = overhead([x for x in run.records if x["type"] == "frame"], run.wall_s, run.metric_workers)
            for k, v in (("wall", ov["frames_wall_s"] + ov["load_s"] + ov["metrics_wait_s"]),
                         ("frames", ov["frames_wall_s"]), ("stage", ov["stage_s"]), ("metrics", ov["metrics_s"]),
                         ("wait", ov["metrics_wait_s"]), ("rest", ov["bookkeeping_s"]), ("load", ov["load_s"])):
                res[n][k].append(v)
    b = statistics.median(bare)
    print("command: python benchmarks/profile_overhead.py " + " ".join(argv if argv is not None else sys.argv[1:]))
    print(f"dataset {cfg.dataset}: {len(frames)} frames x {len(cfg.combinations())} combinations "
          f"({', '.join(c.key for c in cfg.combinations())}), pipeline threads {cfg.num_threads}, "
          f"{os.cpu_count()} CPUs; medians of {a.repeats} runs")
    print(f"  bare pipeline loop (incl. frame loading)   {b:8.2f} s")
    for n in workers:
        med = {k: statistics.median(v) for k, v in res[n].items()}
        where = "in the pipeline's process" if n == 0 else f"in {n} worker process(es), overlapped"
        print(f"  --metric-workers {n}")
        print(f"  profiler frames (incl. loading, waits)     {med['wall']:8.2f} s")
        print(f"    recorded pipeline stages                 {med['stage']:8.2f} s")
        print(f"    metrics (ADD..MSPD, VSD renders)         {med['metrics']:8.2f} s   ({where})")
        print(f"    waiting for metric workers               {med['wait']:8.2f} s")
        print(f"    frame loading                            {med['load']:8.2f} s")
        print(f"    instrumentation / records / cache        {med['rest']:8.3f} s")
        print(f"  instrumentation share of the frames' wall  {100 * med['rest'] / med['frames']:8.2f} %")
        inline = med["metrics"] if n == 0 else 0.0
        print(f"  profiler minus in-process metrics vs bare  {100 * (med['wall'] - inline - b) / b:+8.2f} %")
        print(f"  stage sum vs bare loop                     {100 * (med['stage'] + med['load'] - b) / b:+8.2f} %")
        print(f"  non-pipeline share of the profiler's wall  {100 * (med['wall'] - med['stage']) / med['wall']:8.2f} %"
              "   (metrics or waits + loading + instrumentation; target < 10 %)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Throughput of the synthetic generator (frames/s at 640x480 by default, writing BOP files).

    .venv/bin/python benchmarks/synth_throughput.py [--frames 40] [--runs 3] [--width 640 --height 480]

Prints the command, each run's wall-clock and CPU-time rate, and their medians. The wall
rate is what a user sees; the CPU rate (frames per second of this process's CPU time)
shows the cost independently of other load on a shared machine. Also reports the
in-memory rate (``iter_synth_frames``, no disk) used for on-the-fly training data.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

from cellpose6d.data.synth.config import CameraConfig, SynthConfig
from cellpose6d.data.synth.generator import generate_dataset, iter_synth_frames
from cellpose6d.objects.library import load_builtin


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--views-per-scene", type=int, default=None)
    ap.add_argument("--seed", type=int, default=123)
    a = ap.parse_args()
    print("command:", " ".join([Path(sys.executable).name, *sys.argv]))
    cfg = SynthConfig(camera=CameraConfig(width=a.width, height=a.height))
    if a.views_per_scene:
        cfg = dataclasses.replace(cfg, views_per_scene=a.views_per_scene)
    lib = load_builtin(with_grasps=False)
    print(f"config: {a.width}x{a.height}, parts {cfg.min_parts}-{cfg.max_parts}, views/scene {cfg.views_per_scene}, "
          f"noise on, rgb {cfg.rgb_ext}; {a.frames} frames x {a.runs} runs; load avg {os.getloadavg()[0]:.1f}, "
          f"{os.cpu_count()} CPUs")
    wall, cpu, mem = [], [], []
    for r in range(a.runs):
        tmp = Path(tempfile.mkdtemp(prefix="synth_bench_"))
        try:
            t0, c0 = time.perf_counter(), time.process_time()
            generate_dataset(lib, tmp / "ds", a.frames, seed=a.seed + r, config=cfg, progress=False, write_models=False)
            dt, dc = time.perf_counter() - t0, time.process_time() - c0
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        wall.append(a.frames / dt); cpu.append(a.frames / dc)
        t0 = time.perf_counter()
        for _ in iter_synth_frames(lib, a.frames, seed=a.seed + r, config=cfg):
            pass
        mem.append(a.frames / (time.perf_counter() - t0))
        print(f"run {r}: to disk {wall[-1]:.2f} frames/s wall ({cpu[-1]:.2f} per CPU-s), in memory {mem[-1]:.2f} frames/s")
    print(f"median: to disk {statistics.median(wall):.2f} frames/s wall, {statistics.median(cpu):.2f} frames per CPU-second; "
          f"in memory {statistics.median(mem):.2f} frames/s  (load avg now {os.getloadavg()[0]:.1f})")


if __name__ == "__main__":
    main()

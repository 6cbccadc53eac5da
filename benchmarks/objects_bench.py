"""Object library timings (medians over runs): load_builtin, BOP models folders, grasp sampling.

    python benchmarks/objects_bench.py [--runs 3]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

from cellpose6d.cell import GripperGeometry
from cellpose6d.objects import load_bop_models, load_builtin, sample_antipodal_grasps

from _data import SHARED_DATA as SHARED  # noqa: E402


def median_time(fn, runs: int) -> tuple[float, object]:
    ts, out = [], None
    for _ in range(runs):
        t = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=3)
    a = ap.parse_args()
    print("command:", "python " + " ".join(sys.argv))
    import open3d  # noqa: F401  (import cost kept out of the grasp timings)

    t, lib = median_time(lambda: load_builtin(), a.runs)
    print(f"load_builtin (7 parts, with grasps): {t * 1e3:.0f} ms median of {a.runs}")
    for m in lib:
        t, gs = median_time(lambda: sample_antipodal_grasps(m.mesh, GripperGeometry(), seed=0), a.runs)
        print(f"  grasps {m.name:<14} {len(m.mesh.faces):>5} faces  {len(gs):>4} grasps  {t:.2f} s")
    for ds in ("ycbv", "lmo"):
        d = SHARED / ds / "models"
        if d.is_dir():
            t, bl = median_time(lambda: load_bop_models(d), a.runs)
            faces = sum(len(m.mesh.faces) for m in bl)
            print(f"load_bop_models {ds}: {len(bl)} models, {faces} faces total: {t:.2f} s median of {a.runs}")
    d = SHARED / "ycbv" / "models"
    if d.is_dir():
        bl = load_bop_models(d, obj_ids=[2, 6, 19])
        for m in bl:
            t, gs = median_time(lambda: sample_antipodal_grasps(m.mesh, GripperGeometry(), seed=0), a.runs)
            print(f"  grasps ycbv {m.name} {len(m.mesh.faces)} faces: {len(gs)} grasps {t:.2f} s")


if __name__ == "__main__":
    main()

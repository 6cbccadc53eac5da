"""Timings of geometry + metrics hot spots (medians over several runs).

Run: .venv/bin/python benchmarks/geometry_metrics_bench.py
"""
import sys
import time

import numpy as np
import trimesh

from cellpose6d.eval import metrics as M
from cellpose6d.geometry import (depth_to_normal_angle_image, fill_depth_holes, kabsch, random_rotations,
                                 symmetry_transforms)
from cellpose6d.objects.model import ContinuousSymmetry, ObjectModel
from cellpose6d.types import CameraIntrinsics


def med(fn, n=7):
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


def main():
    rng = np.random.default_rng(0)
    K = CameraIntrinsics(600, 600, 320, 240, 640, 480)
    depth = (0.8 + 0.002 * rng.standard_normal((480, 640))).astype(np.float32)
    depth[rng.random(depth.shape) < 0.05] = 0
    pts = trimesh.sample.sample_surface(trimesh.creation.cylinder(0.03, 0.1), 2000, seed=0)[0]
    cyl = ObjectModel("c", 1, trimesh.creation.cylinder(0.03, 0.1), 0.117,
                      symmetries_continuous=[ContinuousSymmetry(np.array([0.0, 0, 1]))])
    S = symmetry_transforms(cyl, n_continuous=M.BOP_N_CONTINUOUS)
    R1, R2 = random_rotations(2, seed=1)
    t = np.array([0, 0, 0.6])
    src = rng.standard_normal((64, 9, 3))
    print("command:", " ".join(sys.argv))
    print(f"fill_depth_holes 640x480 (5% holes):       {med(lambda: fill_depth_holes(depth)):8.2f} ms")
    print(f"depth_to_normal_angle_image 640x480:       {med(lambda: depth_to_normal_angle_image(depth, K)):8.2f} ms")
    print(f"kabsch batch 64 x 9 keypoints:             {med(lambda: kabsch(src, src + 1.0)):8.2f} ms")
    print(f"add (2000 pts):                            {med(lambda: M.add(R1, t, R2, t, pts)):8.2f} ms")
    print(f"adds (2000 pts, KD-tree):                  {med(lambda: M.adds(R1, t, R2, t, pts)):8.2f} ms")
    print(f"mssd (2000 pts, {len(S)} syms):               {med(lambda: M.mssd(R1, t, R2, t, pts, S)):8.2f} ms")
    print(f"mspd (2000 pts, {len(S)} syms):               {med(lambda: M.mspd(R1, t, R2, t, pts, K, S)):8.2f} ms")


if __name__ == "__main__":
    main()

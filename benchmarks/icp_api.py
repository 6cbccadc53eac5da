"""Open3D legacy vs tensor ICP on object-sized clouds: which API the ICP refiners use.

A rendered view of built-in parts (0.5 mm depth noise) is registered onto the part's surface
samples (scene -> model, as the refiners do) from a 5 deg / 5 mm perturbation, with
500 / 1000 / 2000 observed points, point-to-point (8000 model samples) and point-to-plane
(2000 samples with normals). Both APIs run a fixed number of iterations (convergence
thresholds 0) so the per-call cost compares like for like. Median over --runs, wall and
process-CPU time, for Open3D limited to 1 thread and unlimited.

    .venv/bin/python benchmarks/icp_api.py [--runs 15] [--iterations 20]
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from cellpose6d.geometry.clouds import open3d_threads, voxel_subsample
from cellpose6d.geometry.transforms import backproject, invert, make_pose
from cellpose6d.objects.cache import dense_model_points
from cellpose6d.objects.library import load_builtin
from cellpose6d.render.raycast import render_depth
from cellpose6d.types import CameraIntrinsics

reg, treg = o3d.pipelines.registration, o3d.t.pipelines.registration
K = CameraIntrinsics(600.0, 600.0, 319.5, 239.5, 640, 480)


def legacy(src, dst, dst_n, T0, corr, iters, p2l):
    s = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    t = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(dst))
    if p2l:
        t.normals = o3d.utility.Vector3dVector(dst_n)
    est = reg.TransformationEstimationPointToPlane() if p2l else reg.TransformationEstimationPointToPoint()
    return np.asarray(reg.registration_icp(s, t, corr, T0, est, reg.ICPConvergenceCriteria(0.0, 0.0, iters)).transformation)


def tensor(src, dst, dst_n, T0, corr, iters, p2l):
    s = o3d.t.geometry.PointCloud(o3d.core.Tensor(src))
    t = o3d.t.geometry.PointCloud(o3d.core.Tensor(dst))
    if p2l:
        t.point.normals = o3d.core.Tensor(dst_n)
    est = treg.TransformationEstimationPointToPlane() if p2l else treg.TransformationEstimationPointToPoint()
    res = treg.icp(s, t, corr, o3d.core.Tensor(T0), est, treg.ICPConvergenceCriteria(0.0, 0.0, iters))
    return res.transformation.numpy()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=15)
    ap.add_argument("--iterations", type=int, default=20)
    a = ap.parse_args(argv)
    print("command:", " ".join([sys.argv[0]] + (argv if argv is not None else sys.argv[1:])))
    print(f"open3d {o3d.__version__}, default max threads {o3d.utility.get_max_threads()}")
    lib = load_builtin(with_grasps=False)
    cases = []
    for name in ("housing", "l_bracket"):
        m = lib[name]
        T = make_pose(Rotation.from_euler("xyz", [30, -25, 10], degrees=True).as_matrix(), [0.0, 0.0, 0.45])
        depth, ids = render_depth([m.mesh], [T], K)
        rng = np.random.default_rng(0)
        depth = np.where(depth > 0, depth + rng.normal(0, 5e-4, depth.shape), 0).astype(np.float32)
        obs = backproject(depth, K, ids == 0)
        T0 = T.copy()
        T0[:3, :3] = Rotation.from_euler("z", 5, degrees=True).as_matrix() @ T[:3, :3]
        T0[:3, 3] += [0.005, 0, 0]
        cases.append((m, obs, invert(T0)))
    print(f"{'points':>6} {'method':>6} {'threads':>7} | {'legacy wall':>11} {'tensor wall':>11} | "
          f"{'legacy CPU':>10} {'tensor CPU':>10}  (ms, median of {a.runs} x {len(cases)} parts, "
          f"{a.iterations} iterations)")
    for n in (500, 1000, 2000):
        for p2l in (False, True):
            for threads in (1, None):
                row = {}
                for api, fn in (("legacy", legacy), ("tensor", tensor)):
                    wall, cpu = [], []
                    for m, obs, T0 in cases:
                        src = voxel_subsample(obs, 0.0, n, seed=0)
                        dst, dst_n = dense_model_points(m, None if p2l else 8000)
                        corr = 0.05 * m.diameter
                        with open3d_threads(threads):
                            fn(src, dst, dst_n, T0, corr, a.iterations, p2l)  # warm-up
                            for _ in range(a.runs):
                                t0, c0 = time.perf_counter(), time.process_time()
                                fn(src, dst, dst_n, T0, corr, a.iterations, p2l)
                                wall.append(time.perf_counter() - t0)
                                cpu.append(time.process_time() - c0)
                    row[api] = (1e3 * np.median(wall), 1e3 * np.median(cpu))
                print(f"{n:6d} {'p2l' if p2l else 'p2p':>6} {threads or 'all':>7} | {row['legacy'][0]:11.2f} "
                      f"{row['tensor'][0]:11.2f} | {row['legacy'][1]:10.2f} {row['tensor'][1]:10.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

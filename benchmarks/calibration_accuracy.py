"""Calibration accuracy on simulated data with known truth, beside plain OpenCV.

Per seed: 15 views (1280x960) of an 8x6 ChArUco board through a distorted lens (blur +
noise; robot repeatability 0.1 mm / 0.02 deg), then

* the workflow (``cellpose6d.calibrate``): detection, intrinsics with outlier rejection,
  PnP, every hand-eye method, maximum-likelihood refinement, the best chosen by residual;
* the same with ``--refine-intrinsics`` (camera refined jointly with the hand-eye);
* the anchor: OpenCV used directly (``anchor_opencv``, CharucoDetector -> calibrateCamera ->
  calibrateHandEye Park), the careful 30-line script a cell integrator would write;
* the whole chain: an L bracket resting in the bin at a known base-frame pose, imaged through
  the true camera (eye-in-hand: from a tool pose 0.55 m above the bin, its reported pose
  times the calibrated T_tcp_cam), found by a Pipeline (FPFH + ICP, given mask) built from
  each calibration, compared with the truth in the base frame; "true calibration" runs the
  same Pipeline with the true camera and hand-eye (the pipeline's own share of the error),
  "distortion ignored" the workflow's calibration without its distortion model.

    python benchmarks/calibration_accuracy.py --seeds 5 [--eye-in-hand] [--out results.json]
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import trimesh
from tqdm import tqdm

import cellpose6d as cp
from cellpose6d.calibrate.boards import BoardDetector
from cellpose6d.calibrate.handeye import board_poses, solve_handeye
from cellpose6d.calibrate.intrinsics import calibrate_intrinsics, detect_views, draw_coverage
from cellpose6d.calibrate.simulate import (BoardRenderer, default_camera, render_depth_distorted,
                                           simulate_calibration)
from cellpose6d.cell import default_cell
from cellpose6d.config import CollisionConfig, GraspConfig, PipelineConfig, StageConfig
from cellpose6d.geometry.rotations import axis_angle_to_matrix
from cellpose6d.objects.library import load_builtin
from cellpose6d.types import CameraIntrinsics

SPEC = "charuco:8x6:30:22:DICT_5X5_100"


def anchor_opencv(images, T_base_tcp, eye_in_hand, square=0.030, marker=0.022, size=(1280, 960)):
    """Plain OpenCV: returns (K 3x3, dist, rms px, hand-eye 4x4)."""
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_5X5_100)
    board = cv2.aruco.CharucoBoard((8, 6), square, marker, d)
    det = cv2.aruco.CharucoDetector(board)
    obj, img, keep = [], [], []
    for i, im in enumerate(images):
        corners, ids, _, _ = det.detectBoard(im)
        if ids is not None and len(ids) >= 8:
            o, p = board.matchImagePoints(corners, ids)
            obj.append(o)
            img.append(p)
            keep.append(i)
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, size, None, None)
    R_g, t_g = [], []
    for i in keep:
        T = T_base_tcp[i] if eye_in_hand else np.linalg.inv(T_base_tcp[i])
        R_g.append(T[:3, :3])
        t_g.append(T[:3, 3])
    R_t = [cv2.Rodrigues(r)[0] for r in rvecs]
    R, t = cv2.calibrateHandEye(R_g, t_g, R_t, tvecs, method=cv2.CALIB_HAND_EYE_PARK)
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = R, t.ravel()
    return K, dist.ravel(), rms, X


def pose_err(T_true, T):
    D = np.linalg.inv(T_true) @ T
    ang = np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1)))
    return 1000 * float(np.linalg.norm(T_true[:3, 3] - T[:3, 3])), float(ang)


def k_err(K, Kt):
    """Percent errors of fx, fy, cx, cy."""
    return [100 * abs(float(a) / float(b) - 1) for a, b in zip((K[0, 0], K[1, 1], K[0, 2], K[1, 2]),
                                                                 (Kt.fx, Kt.fy, Kt.cx, Kt.cy))]


def chain(lib, K_model, T_base_cam, depth, mask, T_base_obj):
    """Base-frame error (mm, deg) of the part found by a Pipeline with this calibration."""
    cell = default_cell().with_camera(K_model, T_base_cam)
    cfg = PipelineConfig(segmenter=StageConfig("gt"), estimator=StageConfig("fpfh"), refiner=StageConfig("icp-p2l"),
                         fallback_estimator=None, fallback_max_violation=None,
                         collision=CollisionConfig(enabled=False), grasps=GraspConfig(enabled=False))
    frame = cp.Frame(depth=depth, intrinsics=K_model, T_base_cam=T_base_cam)
    res = cp.Pipeline(lib, cell, cfg)(frame, instances=[cp.Instance(mask, ["l_bracket"])])
    return pose_err(T_base_obj, res[0].T_base_obj)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--views", type=int, default=15)
    ap.add_argument("--eye-in-hand", action="store_true")
    ap.add_argument("--out", default=None, help="JSON of all figures")
    ap.add_argument("--coverage-png", default=None, help="write the first seed's coverage picture here")
    a = ap.parse_args()
    K_true = default_camera(1280, 960)
    renderer = BoardRenderer(SPEC, K_true, supersample=3)
    lib = load_builtin().subset(["l_bracket"])
    mesh = lib["l_bracket"].mesh
    # resting poses on a plane (z up, lowest point at z = 0), the three most probable
    stable = list(trimesh.poses.compute_stable_poses(mesh)[0][:3])
    rows = []
    for seed in tqdm(range(a.seeds), desc="seeds", unit="seed"):
        sim = simulate_calibration(SPEC, K_true, a.views, eye_in_hand=a.eye_in_hand, seed=seed, renderer=renderer)
        # workflow
        t0 = time.perf_counter()
        dets, missing = detect_views(list(zip(sim.names, sim.images)), BoardDetector(SPEC))
        intr = calibrate_intrinsics(dets, (1280, 960), not_found=missing)
        t1 = time.perf_counter()
        he = solve_handeye(dict(zip(sim.names, sim.T_base_tcp_reported)), board_poses(dets, intr.intrinsics), dets,
                           intr.intrinsics, a.eye_in_hand)
        t2 = time.perf_counter()
        hj = solve_handeye(dict(zip(sim.names, sim.T_base_tcp_reported)), board_poses(dets, intr.intrinsics), dets,
                           intr.intrinsics, a.eye_in_hand, refine_intrinsics=True)
        t2j = time.perf_counter()
        if seed == 0 and a.coverage_png:
            draw_coverage(dets, intr, a.coverage_png)
        # anchor
        t3 = time.perf_counter()
        K_a, dist_a, rms_a, X_a = anchor_opencv(sim.images, sim.T_base_tcp_reported, a.eye_in_hand)
        t4 = time.perf_counter()
        row = {"seed": seed, "intrinsics_pct": k_err(intr.intrinsics.K, K_true), "rms_px": intr.rms_px,
               "rejected": intr.rejected, "coverage": intr.coverage,
               "anchor_intrinsics_pct": k_err(K_a, K_true), "anchor_rms_px": float(rms_a),
               "methods": {c.method: pose_err(sim.T_handeye, c.X) for c in he.candidates},
               "chosen": he.method, "workflow": pose_err(sim.T_handeye, he.T), "anchor": pose_err(sim.T_handeye, X_a),
               "joint": pose_err(sim.T_handeye, hj.T), "joint_intrinsics_pct": k_err(hj.intrinsics.K, K_true),
               "time_s": {"intrinsics": t1 - t0, "handeye": t2 - t1, "handeye --refine-intrinsics": t2j - t2,
                          "anchor": t4 - t3}}
        # the whole chain: the part resting on the bin floor in one of its stable poses
        rng = np.random.default_rng(100 + seed)
        T_base_obj = np.eye(4)
        T_base_obj[:3, :3] = axis_angle_to_matrix([0, 0, rng.uniform(-np.pi, np.pi)])
        T_base_obj[:3, 3] = [0.6 + rng.uniform(-0.12, 0.12), rng.uniform(-0.09, 0.09), 0.01]
        T_base_obj = T_base_obj @ stable[int(rng.integers(len(stable)))]
        if a.eye_in_hand:  # the tool holds the camera 0.55 m above the bin, looking down
            T_base_view = np.eye(4)
            T_base_view[:3, :3] = np.diag([1.0, -1.0, -1.0])
            T_base_view[:3, 3] = [0.6, 0.0, 0.55]
            T_tcp = T_base_view @ np.linalg.inv(sim.T_handeye)  # the actual tool pose
            noise = np.eye(4)  # the robot reports that pose within its repeatability
            noise[:3, :3] = axis_angle_to_matrix(rng.normal(0, np.deg2rad(0.02), 3))
            noise[:3, 3] = rng.normal(0, 1e-4, 3)
            T_rep = T_tcp @ noise
            cams = {"workflow": T_rep @ he.T, "workflow --refine-intrinsics": T_rep @ hj.T, "anchor": T_rep @ X_a,
                    "true calibration": T_base_view}
        else:
            T_base_view = sim.T_handeye
            cams = {"workflow": he.T, "workflow --refine-intrinsics": hj.T, "anchor": X_a,
                    "true calibration": T_base_view}
        depth, ids = render_depth_distorted([mesh], [np.linalg.inv(T_base_view) @ T_base_obj], K_true)
        K_anchor = CameraIntrinsics.from_K(K_a, 1280, 960, dist_a)
        models = {"workflow": intr.intrinsics, "workflow --refine-intrinsics": hj.intrinsics, "anchor": K_anchor,
                  "true calibration": K_true}
        row["chain"] = {k: chain(lib, models[k], cams[k], depth, ids == 0, T_base_obj) for k in cams}
        row["chain"]["distortion ignored"] = chain(lib, replace(intr.intrinsics, dist=None), cams["workflow"],
                                                   depth, ids == 0, T_base_obj)
        rows.append(row)
    report(rows, a)
    if a.out:
        Path(a.out).write_text(json.dumps(rows, indent=1))


def _stat(vals):
    v = np.asarray(vals, dtype=float)
    return f"{np.median(v):.4f} / {v.max():.4f}"


def report(rows, a) -> None:
    n = len(rows)
    print(f"\n{n} seeds, {a.views} views 1280x960, {SPEC}, {'eye-in-hand' if a.eye_in_hand else 'eye-to-hand'}; "
          "median / max over seeds")
    print("intrinsics error %          fx               fy               cx               cy           RMS px")
    for key, rk in (("workflow", "intrinsics_pct"), ("anchor", "anchor_intrinsics_pct"),
                    ("joint", "joint_intrinsics_pct")):
        e = np.array([r[rk] for r in rows])
        rms = [r["rms_px" if key == "workflow" else "anchor_rms_px"] for r in rows] if key != "joint" else None
        print(f"  {key:<14} " + "  ".join(f"{_stat(e[:, j]):>15}" for j in range(4))
              + (f"  {_stat(rms):>15}" if rms else "   (handeye --refine-intrinsics)"))
    print("hand-eye error              mm               deg")
    names = list(rows[0]["methods"])
    labels = {"workflow": "workflow (chosen)", "joint": "--refine-intrinsics", "anchor": "anchor (Park)"}
    for m in names + ["workflow", "joint", "anchor"]:
        vals = np.array([r["methods"][m] if m in names else r[m] for r in rows])
        label = labels.get(m, m)
        print(f"  {label:<22} {_stat(vals[:, 0]):>15}  {_stat(vals[:, 1]):>15}")
    print("  chosen methods: " + ", ".join(sorted({r['chosen'] for r in rows})))
    print("whole chain, part in base frame   mm               deg")
    for k in rows[0]["chain"]:
        v = np.array([r["chain"][k] for r in rows])
        print(f"  {k:<28} {_stat(v[:, 0]):>15}  {_stat(v[:, 1]):>15}")
    for k in rows[0]["time_s"]:
        t = np.array([r["time_s"][k] for r in rows])
        print(f"time {k}: median {np.median(t):.2f} s, p95 {np.percentile(t, 95):.2f} s")


if __name__ == "__main__":
    main()

"""Pipeline.plausible_depth_range: computed once per (cell, camera pose); a frame with
another hand-eye pose, or a cell whose pose changed, gets its own range."""
import numpy as np

import cellpose6d as cp
from cellpose6d.cell import default_cell
from cellpose6d.config import PipelineConfig
from cellpose6d.objects.library import load_builtin


def test_depth_range_follows_the_pose():
    cell = default_cell()
    pipe = cp.Pipeline(load_builtin(), cell, PipelineConfig.from_dict(
        {"segmenter": "gt", "estimator": "fpfh", "refiner": "icp-p2l", "fallback_estimator": None,
         "fallback_max_violation": None}))
    K = cell.intrinsics
    depth = np.full((K.height, K.width), 0.8, np.float32)
    T_up = cell.T_base_cam.copy()
    T_up[2, 3] += 0.3  # camera 0.3 m higher: the bin floor farther away
    f0, f1 = cp.Frame(depth, K, T_base_cam=cell.T_base_cam), cp.Frame(depth, K, T_base_cam=T_up)
    r0 = pipe.plausible_depth_range(f0)
    assert r0 == cell.plausible_depth_range()
    r1 = pipe.plausible_depth_range(f1)
    assert r1 == cell.with_camera(K, T_up).plausible_depth_range() and r1[1] > r0[1]
    assert pipe.plausible_depth_range(f0) == r0  # back to the first pose
    pipe.cell = cell.with_camera(K, T_up)  # another cell: the frame without a pose takes its range
    assert pipe.plausible_depth_range(cp.Frame(depth, K)) == r1

"""Whole Pipeline on the learned path with every network on torch, then on onnxruntime.

One generated bin frame, the ``auto`` segmenter, a learned estimator and its learned refiner
(the product default's other stages: verification, second opinion, collision, grasps). Prints
per part the largest translation (m) and rotation-element differences and the score
difference between the two backends, and the median call time of each (``--calls``).

    python benchmarks/onnx_pipeline_check.py --estimator pixelfusion-rgbd --calls 5
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--estimator", default="pixelfusion-rgbd")
    ap.add_argument("--parts", type=int, default=6)
    ap.add_argument("--seed", type=int, default=3, help="seed of the generated frame")
    ap.add_argument("--calls", type=int, default=5, help="timed calls per backend (after one warm-up call)")
    args = ap.parse_args(argv)

    import cellpose6d as cp
    from cellpose6d.cell import default_cell
    from cellpose6d.config import PipelineConfig, StageConfig
    from cellpose6d.data.synth.config import SynthConfig
    from cellpose6d.data.synth.generator import iter_synth_frames
    from cellpose6d.objects.library import load_builtin

    lib = load_builtin()
    s = next(iter(iter_synth_frames(lib, n_frames=1, seed=args.seed,
                                    config=SynthConfig(min_parts=args.parts, max_parts=args.parts))))
    cell = default_cell().with_camera(s.frame.intrinsics, s.frame.T_base_cam)
    res = {}
    for b in ("torch", "onnx"):
        cfg = PipelineConfig.product_default().replace(
            segmenter=StageConfig("auto", {"backend": b}), estimator=StageConfig(args.estimator, {"backend": b}),
            refiner=StageConfig("learned", {"base": args.estimator, "backend": b}))
        pipe = cp.Pipeline(lib, cell, cfg)
        pipe.run(s.frame)
        ts = []
        for _ in range(args.calls):
            t0 = time.perf_counter()
            res[b] = pipe.run(s.frame)
            ts.append((time.perf_counter() - t0) * 1e3)
        print(f"{b}: median {np.median(ts):.1f} ms per call; "
              f"{[(r.obj_id, round(r.score, 4), r.grasp_ready) for r in res[b]]}")
    a, o = res["torch"], res["onnx"]
    same = [r.obj_id for r in a] == [r.obj_id for r in o] and [r.grasp_ready for r in a] == [r.grasp_ready for r in o]
    print(f"same parts and grasp flags: {same}")
    for x, y in zip(a, o):
        print(f"{x.obj_id:12s} translation {np.abs(x.T_cam_obj[:3, 3] - y.T_cam_obj[:3, 3]).max():.2e} m, "
              f"rotation element {np.abs(x.T_cam_obj[:3, :3] - y.T_cam_obj[:3, :3]).max():.2e}, "
              f"score {abs(x.score - y.score):.2e}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())

"""A cell-controller loop: frames in, the best grasp-ready part out, the robot picks it.

The camera and the robot are the cell's own; here synthetic bin frames stand in for the
camera and a printing robot for the arm. Replace ``frames()`` and ``Robot`` with yours.

    python examples/cell_controller.py --frames 3
"""
from __future__ import annotations

import argparse
from typing import Iterator

import numpy as np

import cellpose6d as cp
from cellpose6d.cell import default_cell
from cellpose6d.data.synth.config import SynthConfig
from cellpose6d.data.synth.generator import iter_synth_frames
from cellpose6d.objects.library import load_builtin


class Robot:
    """Stand-in for the arm's driver: move the TCP to a base-frame pose and close the jaws."""

    def pick(self, T_base_tcp: np.ndarray, width: float) -> bool:
        x, y, z = T_base_tcp[:3, 3]
        print(f"  robot: pick at base ({x:.3f}, {y:.3f}, {z:.3f}) m, open {width * 1e3:.0f} mm")
        return True


def frames(n: int, library: cp.ObjectLibrary) -> Iterator[cp.Frame]:
    for s in iter_synth_frames(library, n_frames=n, seed=1234, config=SynthConfig(min_parts=3, max_parts=6)):
        yield s.frame


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=3)
    args = ap.parse_args()
    library = load_builtin()
    robot = Robot()
    # Load once (object library, networks, cell geometry); call once per frame.
    with cp.Pipeline(library, cell=default_cell(), config=cp.PipelineConfig.product_default()) as pipeline:
        for i, frame in enumerate(frames(args.frames, library)):
            # The synthetic camera moves between frames; a real cell's camera is fixed.
            pipeline.cell = default_cell().with_camera(frame.intrinsics, frame.T_base_cam)
            results = pipeline(frame)
            ready = [r for r in results if r.grasp_ready]
            print(f"frame {i}: {len(results)} parts, {len(ready)} grasp-ready "
                  f"({sum(pipeline.last_timings_ms.values()):.0f} ms)")
            if not ready:
                print("  nothing pickable: ask for a bin shake / new frame")
                continue
            best = max(ready, key=lambda r: (r.grasps[0].score, r.score))
            g = best.grasps[0]
            print(f"  best: {best.obj_id} score {best.score:.2f}, grasp clearance {g.clearance * 1e3:.1f} mm")
            robot.pick(g.T_base_tcp, g.width)


if __name__ == "__main__":
    main()

"""``cellpose6d demo``: generate a bin scene of the built-in parts, run the pipeline, print a
table (part, pose error vs ground truth, score, grasps, per-stage ms), write an overlay PNG and
a PLY of the scene with the posed models. No arguments needed."""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from .common import add_stage_arguments, check_output, config_from_args


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=7, help="scene seed (default 7)")
    p.add_argument("--parts", type=int, default=6, help="parts dropped into the bin (default 6)")
    p.add_argument("--out", default="out/demo", help="output folder for overlay.png and scene.ply")
    p.add_argument("--masks", choices=["auto", "gt"], default=None,
                   help="auto = the pipeline's own segmentation (learned where its weights fit, else "
                        "classical); gt = ground-truth masks (default: the config's segmenter)")
    add_stage_arguments(p)


def run(args: argparse.Namespace) -> int:
    check_output(args.out, "dir")
    from ..cell import default_cell
    from ..data.bop import gt_instances
    from ..data.synth.config import SynthConfig
    from ..data.synth.generator import iter_synth_frames
    from ..eval.metrics import add_or_adds
    from ..objects.library import load_builtin
    from ..pipeline import Pipeline
    from .draw import draw_results, write_png, write_scene_ply

    lib = load_builtin()
    cfg = config_from_args(args, masks=args.masks)
    synth_cfg = SynthConfig(min_parts=args.parts, max_parts=args.parts)
    sample = next(iter(iter_synth_frames(lib, n_frames=1, seed=args.seed, config=synth_cfg)))
    frame = sample.frame
    cell = default_cell().with_camera(frame.intrinsics, frame.T_base_cam)
    given, _ = gt_instances(sample, lib, min_px=1)
    pipe = Pipeline(lib, cell, cfg)
    results = pipe(frame, instances=given)

    print(f"scene seed {args.seed}: {len(sample.gt)} parts in the bin, {len(results)} found "
          f"(segmenter {cfg.segmenter.name}, estimator {cfg.estimator.name}, refiner {cfg.refiner.name})")
    hdr = f"{'part':<16}{'err mm':>8}{'<0.1d':>6}{'score':>7}{'ready':>6}{'grasps':>7}" \
          f"{'seg':>6}{'est':>7}{'ref':>6}{'ver':>6}{'col':>6}  ms"
    print(hdr)
    used: set[int] = set()
    n_ok = 0
    for r in results:
        m = lib[r.obj_id]
        # Nearest unused GT instance of the same object.
        cands = [(np.linalg.norm(g.T_cam_obj[:3, 3] - r.T_cam_obj[:3, 3]), i) for i, g in enumerate(sample.gt)
                 if lib[g.obj_id].name == m.name and i not in used]
        err = float("nan")
        if cands:
            _, gi = min(cands)
            used.add(gi)
            g = sample.gt[gi]
            err = add_or_adds(r.T_cam_obj[:3, :3], r.T_cam_obj[:3, 3], g.T_cam_obj[:3, :3], g.T_cam_obj[:3, 3],
                              m.points, symmetric=m.adds_symmetric)
        ok = bool(err < 0.1 * m.diameter)
        n_ok += ok
        t = r.timings_ms
        print(f"{m.name:<16}{err * 1e3:>8.1f}{'yes' if ok else 'no':>6}{r.score:>7.2f}"
              f"{'yes' if r.grasp_ready else 'no':>6}{len(r.grasps):>7}{t.get('segment', 0):>6.0f}"
              f"{t.get('estimate', 0):>7.0f}{t.get('refine', 0):>6.0f}{t.get('verify', 0):>6.0f}"
              f"{t.get('collide', 0):>6.0f}")
    tot = sum(pipe.last_timings_ms.values())
    print(f"{n_ok}/{len(results)} within 0.1 diameter (ADD(-S)); frame total {tot:.0f} ms "
          + " ".join(f"{k}={v:.0f}" for k, v in pipe.last_timings_ms.items()))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_png(out / "overlay.png", draw_results(frame, results, lib))
    write_scene_ply(out / "scene.ply", frame, results, lib)
    print(f"wrote {out / 'overlay.png'} and {out / 'scene.ply'}")
    return 0

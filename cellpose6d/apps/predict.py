"""``cellpose6d predict``: run the pipeline over a BOP dataset, write a BOP results CSV
(one row per estimated instance; ``time`` = that image's seconds, bop_toolkit convention)."""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from tqdm import tqdm

from .common import add_stage_arguments, check_output, config_from_args


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset", required=True, help="BOP dataset dir (or split / scene dir)")
    p.add_argument("--out", required=True, help="results CSV path (must not exist unless --overwrite)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing results CSV")
    p.add_argument("--masks", choices=["gt", "auto"], default="gt", help="gt masks, or auto: the pipeline's own segmentation")
    p.add_argument("--objects", default=None,
                   help="object library: 'builtin', a BOP models dir, a library dir (default: DATASET/models if present)")
    p.add_argument("--cell", default=None, help="cell YAML (bin/table geometry, gripper); optional")
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    add_stage_arguments(p)


def run(args: argparse.Namespace) -> int:
    from ..data.bop import BopDataset, ResultRow, gt_instances, write_results_csv
    from ..objects.library import load_library
    from ..pipeline import Pipeline

    from ..errors import DatasetError

    check_output(args.out, "file", overwrite=args.overwrite)
    ds = BopDataset(args.dataset)
    if args.masks == "gt" and not (ds.has_gt and ds.has_masks):
        missing = "scene_gt.json" if not ds.has_gt else "mask_visib/"
        raise DatasetError(f"{args.dataset}: --masks gt needs ground truth, but a scene has no {missing}; "
                           "expected a BOP split with GT (or use --masks auto)")
    objects = args.objects
    if objects is None:
        guess = [Path(args.dataset) / "models", Path(args.dataset).parent / "models",
                 Path(args.dataset).parent.parent / "models"]
        objects = next((str(g) for g in guess if g.is_dir()), "builtin")
    lib = load_library(objects)
    cfg = config_from_args(args, masks=args.masks)
    # Grasps need the cell's gripper; without a cell file only poses + verification are computed.
    if args.cell is None:
        cfg.collision.enabled = False
        cfg.grasps.enabled = False
    pipe = Pipeline(lib, args.cell, cfg)
    rows = []
    n = 0
    for s in tqdm(ds.samples(), total=len(ds) if args.max_frames is None else min(len(ds), args.max_frames),
                  desc="predict", unit="frame"):
        if args.max_frames is not None and n >= args.max_frames:
            break
        n += 1
        given, _ = gt_instances(s, lib)
        t0 = time.perf_counter()
        results = pipe(s.frame, instances=given)
        dt = time.perf_counter() - t0
        for r in results:
            rows.append(ResultRow(s.scene_id, s.im_id, lib[r.obj_id].obj_id, float(r.score),
                                  r.T_cam_obj[:3, :3], r.T_cam_obj[:3, 3], dt))
    write_results_csv(args.out, rows)
    print(f"wrote {len(rows)} estimates for {n} frames to {args.out}")
    return 0

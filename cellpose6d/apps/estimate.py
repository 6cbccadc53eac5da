"""``cellpose6d estimate``: run the pipeline on a user's depth (and RGB) image files."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from .common import add_stage_arguments, check_output, config_from_args


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--depth", required=True, help="depth PNG (uint16)")
    p.add_argument("--depth-scale", type=float, default=0.001,
                   help="metres per depth unit (default 0.001 = mm; BOP ycbv is 0.0001)")
    p.add_argument("--rgb", default=None, help="colour image (PNG/JPG)")
    p.add_argument("--cell", required=True, help="cell YAML (camera intrinsics, T_base_cam, bin, table, gripper)")
    p.add_argument("--objects", default="builtin", help="'builtin', names a,b,c of built-in parts, or a models dir")
    p.add_argument("--out", default=None, help="folder for results.json + overlay.png")
    add_stage_arguments(p)


def _read(path: str, flags: int) -> np.ndarray:
    if not Path(path).is_file():
        raise InputError(f"image file {path} does not exist")
    img = cv2.imread(path, flags)
    if img is None:
        raise InputError(f"could not read image {path}; expected a PNG/JPG")
    return img


def run(args: argparse.Namespace) -> int:
    from ..cell import Cell
    from ..objects.library import load_library
    from ..pipeline import Pipeline
    from ..types import Frame
    from .draw import draw_results, write_png

    if args.out:
        check_output(args.out, "dir")
    cell = Cell.from_yaml(args.cell)
    depth = _read(args.depth, cv2.IMREAD_UNCHANGED)
    if depth.ndim != 2:
        raise InputError(f"depth image {args.depth} has {depth.shape[2]} channels; expected a single-channel PNG")
    rgb = None
    if args.rgb:
        rgb = cv2.cvtColor(_read(args.rgb, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    frame = Frame.from_raw(depth, cell.intrinsics, depth_scale_m=args.depth_scale, rgb=rgb,
                           T_base_cam=cell.T_base_cam, frame_id=Path(args.depth).stem)
    spec = args.objects
    lib = load_library("builtin").subset(spec.split(",")) if ("," in spec or (
        spec != "builtin" and not Path(spec).exists())) else load_library(spec)
    results = Pipeline(lib, cell, config_from_args(args)).run(frame)
    out = []
    for r in results:
        out.append({
            "object": r.obj_id, "score": r.score, "grasp_ready": r.grasp_ready,
            "T_cam_obj": r.T_cam_obj.tolist(),
            "T_base_obj": None if r.T_base_obj is None else r.T_base_obj.tolist(),
            "grasps": [{"T_base_tcp": None if g.T_base_tcp is None else g.T_base_tcp.tolist(),
                        "T_cam_tcp": g.T_cam_tcp.tolist(), "width_m": g.width, "clearance_m": g.clearance}
                       for g in r.grasps],
            "notes": r.notes, "timings_ms": r.timings_ms,
        })
        print(f"{r.obj_id:<16} score {r.score:.2f} grasp-ready {r.grasp_ready} grasps {len(r.grasps)}")
    if args.out:
        o = Path(args.out)
        o.mkdir(parents=True, exist_ok=True)
        (o / "results.json").write_text(json.dumps(out, indent=1))
        write_png(o / "overlay.png", draw_results(frame, results, lib))
        print(f"wrote {o / 'results.json'} and {o / 'overlay.png'}")
    else:
        print(json.dumps(out))
    return 0

"""``cellpose6d synth``: write a synthetic bin-picking dataset in BOP format.

Example::

    cellpose6d synth --objects builtin --frames 200 --seed 7 --out out/synth
    cellpose6d synth --objects builtin --frames 200 --randomised --sensor kinect --out out/synth-kinect
    cellpose6d synth --objects builtin --frames 200 --randomised --distractors 1 4 --out out/synth-distractors
    cellpose6d synth --objects builtin --frames 200 --tabletop --cell examples/tabletop_cell.yaml --out out/synth-upright
"""
from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

from ...errors import ConfigError
from .config import LAYOUTS, SENSORS, SynthConfig


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--objects", default="builtin",
                   help="object library: 'builtin', comma-separated built-in names, a BOP models dir or a library dir")
    p.add_argument("--frames", type=int, required=True, help="number of images to generate")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed -> byte-identical output)")
    p.add_argument("--out", required=True, help="output dataset directory (its split folder must be empty)")
    p.add_argument("--min-parts", type=int, default=None, help="fewest parts per pile (default 1)")
    p.add_argument("--max-parts", type=int, default=None, help="most parts per pile (default 8)")
    p.add_argument("--views-per-scene", type=int, default=None, help="camera views of each dropped pile (default 4)")
    p.add_argument("--width", type=int, default=None, help="image width in px (default 640)")
    p.add_argument("--height", type=int, default=None, help="image height in px (default 480)")
    p.add_argument("--no-noise", action="store_true", help="turn every depth-sensor noise effect off")
    p.add_argument("--sensor", choices=SENSORS, default=None,
                   help="depth-sensor model (docs/sensors.md); default basic, mixed with --randomised")
    p.add_argument("--randomised", action="store_true",
                   help="start from the training preset SynthConfig.randomised() (random looks, wider camera "
                        "ranges, mixed sensor) instead of the defaults; a --config file is read on top of it")
    p.add_argument("--tabletop", action="store_true",
                   help="start from the table-top preset SynthConfig.tabletop() (parts standing apart in stable "
                        "poses, oblique cameras 0.5-1.5 m away) instead of the defaults; not with --randomised")
    p.add_argument("--layout", choices=LAYOUTS, default=None,
                   help="pile: dropped into the bin with physics (default); upright: standing apart in stable "
                        "poses on the bin floor, or on the table in a cell without a bin")
    p.add_argument("--distractors", type=int, nargs=2, default=None, metavar=("LOW", "HIGH"),
                   help="objects outside the library per pile, uniform in [LOW, HIGH] (default 0 0: none; "
                        "they occlude the parts but are not ground truth)")
    p.add_argument("--config", default=None, help="YAML file with SynthConfig fields (flags override it)")
    p.add_argument("--cell", default=None, help="cell YAML (bin/table geometry); default: the built-in default cell")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def _library(spec: str):
    """'builtin' / a path / 'a+b' -> load_library; otherwise comma-separated built-in names."""
    from ...objects.library import load_builtin, load_library
    if spec.startswith("builtin") or "+" in spec or Path(spec).exists():
        return load_library(spec, with_grasps=False)
    names = [s.strip() for s in spec.split(",") if s.strip()]
    return load_builtin(with_grasps=False).subset(names)


def build_config(args: argparse.Namespace) -> SynthConfig:
    if args.randomised and args.tabletop:
        raise ConfigError("--randomised and --tabletop are two starting presets; choose one (a --config YAML "
                          "can add the other's fields)")
    cfg = (SynthConfig.randomised() if args.randomised else
           SynthConfig.tabletop() if args.tabletop else SynthConfig())
    if args.config:
        cfg = cfg.updated_from_yaml(args.config)
    over = {k: v for k, v in (("min_parts", args.min_parts), ("max_parts", args.max_parts),
                               ("views_per_scene", args.views_per_scene),
                               ("sensor", args.sensor), ("layout", args.layout))
            if v is not None}
    cfg = dataclasses.replace(cfg, **over)
    cam = {k: v for k, v in (("width", args.width), ("height", args.height)) if v is not None}
    if cam:
        cfg = dataclasses.replace(cfg, camera=dataclasses.replace(cfg.camera, **cam))
    if args.distractors is not None:
        cfg = cfg.with_distractors(tuple(args.distractors), size_m=cfg.distractors.size_m,
                                   kinds=cfg.distractors.kinds)
    if args.no_noise:
        cfg = cfg.noise_free()
    return cfg.validate()


def run(args: argparse.Namespace) -> int:
    from ...cell import Cell, default_cell
    from .generator import generate_dataset
    if args.frames < 1:
        raise ConfigError(f"--frames must be >= 1, got {args.frames}")
    cfg = build_config(args)
    cell = Cell.from_yaml(args.cell) if args.cell else default_cell()
    lib = _library(args.objects)
    t0 = time.perf_counter()
    out = generate_dataset(lib, args.out, args.frames, seed=args.seed, config=cfg, cell=cell,
                           progress=not args.no_progress)
    dt = time.perf_counter() - t0
    print(f"wrote {args.frames} frames of {len(lib)} objects to {out / cfg.split} "
          f"in {dt:.1f} s ({args.frames / dt:.2f} frames/s)")
    return 0

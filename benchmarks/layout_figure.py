"""One generated scene as a figure: the colour and depth of its first views side by side
(each view at half size), for docs/sensors.md.

    python benchmarks/layout_figure.py --tabletop --cell examples/tabletop_cell.yaml --seed 3 \\
        --out docs/figures/synth_upright_scene.png

``--tabletop`` renders with ``SynthConfig.tabletop()`` (parts standing in stable poses), else
``SynthConfig()`` (a pile); ``--config`` reads SynthConfig fields on top.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--objects", default="builtin")
    ap.add_argument("--tabletop", action="store_true")
    ap.add_argument("--config", default=None, help="YAML of SynthConfig fields on top")
    ap.add_argument("--cell", default=None, help="cell YAML (default: the built-in cell)")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--views", type=int, default=2)
    ap.add_argument("--out", required=True, help="PNG path")
    args = ap.parse_args()

    from cellpose6d.cell import Cell
    from cellpose6d.data.synth.cli import _library
    from cellpose6d.data.synth.config import SynthConfig
    from cellpose6d.data.synth.generator import iter_synth_frames

    cfg = SynthConfig.tabletop() if args.tabletop else SynthConfig()
    if args.config:
        cfg = cfg.updated_from_yaml(args.config)
    cell = Cell.from_yaml(args.cell) if args.cell else None
    samples = list(iter_synth_frames(_library(args.objects), args.views, seed=args.seed, config=cfg, cell=cell))
    cols = []
    for s in samples:
        rgb = s.frame.rgb[..., ::-1]
        z = s.frame.depth
        ok = z > 0
        lo, hi = (np.percentile(z[ok], 1), np.percentile(z[ok], 99)) if ok.any() else (0.0, 1.0)
        grey = np.clip(255 * (z - lo) / max(hi - lo, 1e-6), 0, 255).astype(np.uint8)
        depth = cv2.applyColorMap(grey, cv2.COLORMAP_VIRIDIS)
        depth[~ok] = 0  # missing depth in black
        half = (rgb.shape[1] // 2, rgb.shape[0] // 2)
        cols.append(np.concatenate([cv2.resize(rgb, half, interpolation=cv2.INTER_AREA),
                                    cv2.resize(depth, half, interpolation=cv2.INTER_NEAREST)], axis=0))
        print(f"view {s.im_id}: {len(s.gt)} parts, " + ", ".join(f"{n} {g.visib_fract:.2f}" for n, g in
                                                               zip(s.extras["obj_names"], s.gt)))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    from PIL import Image
    # 256-colour palette: the flat-shaded renders lose nothing visible and the file stays small.
    img = Image.fromarray(np.ascontiguousarray(np.concatenate(cols, axis=1)[..., ::-1]))
    img.quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(args.out, optimize=True)
    print(f"wrote {args.out} ({Path(args.out).stat().st_size / 1024:.0f} KiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

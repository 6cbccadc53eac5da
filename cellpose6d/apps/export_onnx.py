"""``cellpose6d export-onnx``: export the learned networks for the onnxruntime backend ahead
of time (the graphs a stage with ``backend: onnx`` would otherwise export when it is built).

    cellpose6d export-onnx --all --out DIR
    cellpose6d export-onnx --estimator pixelfusion-rgbd --refiner pixelfusion-rgbd --out DIR

The files are named by a hash of their weights; a process with ``CELLPOSE6D_ONNX_DIR=DIR``
loads them from there instead of exporting. Needs ``pip install cellpose6d[onnx]``.
"""
from __future__ import annotations

import argparse
import os

from .common import check_output

# The shipped networks with an onnx export (the learned refiners' files are {base}-refiner.pt and
# {base}-refiner-global.pt).
SHIPPED_ESTIMATORS = ("pixelfusion-rgbd", "pixelfusion-depth", "cgaf-rgbd", "cgaf-depth", "dmg6d-depth", "gfanet-rgbd")
SHIPPED_SEGMENTERS = ("centervote-rgbd", "centervote-depth")
REFINER_FILES = (("learned", "refiner"), ("learned-global", "refiner-global"))   # registry name, weights suffix


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--estimator", action="append", default=[], help="learned crop estimator (repeatable)")
    p.add_argument("--refiner", action="append", default=[], metavar="BASE",
                   help="the learned refiner of estimator BASE (its {BASE}-refiner.pt; repeatable)")
    p.add_argument("--refiner-global", action="append", default=[], metavar="BASE",
                   help="the global-head learned refiner of BASE ({BASE}-refiner-global.pt; repeatable)")
    p.add_argument("--segmenter", action="append", default=[], help="centervote-rgbd / centervote-depth (repeatable)")
    p.add_argument("--all", action="store_true", help="every shipped network whose weights are installed")
    p.add_argument("--out", required=True, help="folder for the .onnx files (new or existing)")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime threads of the check sessions")


def run(args: argparse.Namespace) -> int:
    from .. import registry
    from ..config import WEIGHTS_DIR
    from ..errors import ConfigError
    from ..nn.onnx_backend import check_backend

    out = check_output(args.out, "dir")
    check_backend("onnx", "export-onnx")
    est, segs = list(args.estimator), list(args.segmenter)
    refs = [("learned", b) for b in args.refiner] + [("learned-global", b) for b in args.refiner_global]
    if args.all:
        est += [n for n in SHIPPED_ESTIMATORS if (WEIGHTS_DIR / f"{n}.pt").is_file()]
        refs += [(r, n) for n in SHIPPED_ESTIMATORS for r, f in REFINER_FILES
                 if (WEIGHTS_DIR / f"{n}-{f}.pt").is_file()]
        segs += [n for n in SHIPPED_SEGMENTERS if (WEIGHTS_DIR / f"{n}.pt").is_file()]
    if not (est or refs or segs):
        raise ConfigError("export-onnx: nothing to export; expected --all or at least one --estimator, "
                          "--refiner, --refiner-global or --segmenter")
    os.environ["CELLPOSE6D_ONNX_DIR"] = str(out)   # where the stages below write their graphs
    files = []
    for name in dict.fromkeys(est):
        e = registry.create("estimator", name, backend="onnx", num_threads=args.threads)
        files.append(e.backend_net().graph.path)
    for kind, base in dict.fromkeys(refs):
        r = registry.create("refiner", kind, base=base, backend="onnx", num_threads=args.threads)
        # and the estimator it recomputes features with
        files += [r.backend_net().embed_graph.path, r.backend_net().step_graph.path,
                  r.estimator.backend_net().graph.path]
    for name in dict.fromkeys(segs):
        s = registry.create("segmenter", name, backend="onnx", threads=args.threads)
        files.append(s.onnx.graph.path)
    for f in dict.fromkeys(files):
        print(f"{f}  {f.stat().st_size / 1e6:.2f} MB")
    print(f"{len(set(files))} graphs in {out}; use them with CELLPOSE6D_ONNX_DIR={out} and backend: onnx "
          "in the stage params")
    return 0

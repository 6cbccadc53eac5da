"""``cellpose6d`` command line. Each subcommand lives in its own module exposing
``add_arguments(parser)`` and ``run(args) -> int``; this table is the only place that lists them."""
from __future__ import annotations

import argparse
import importlib
import sys

from .errors import CellPoseError

COMMANDS: dict[str, tuple[str, str]] = {
    "objects": ("cellpose6d.objects.cli", "manage the object library (add, list, export-bop)"),
    "synth": ("cellpose6d.data.synth.cli", "generate a synthetic bin-picking dataset in BOP format"),
    "demo": ("cellpose6d.apps.demo", "generate a bin scene, run the pipeline, print and draw the results"),
    "estimate": ("cellpose6d.apps.estimate", "run the pipeline on a user's depth/RGB files"),
    "predict": ("cellpose6d.apps.predict", "run the pipeline over a BOP dataset and write a BOP results CSV"),
    "train": ("cellpose6d.train.cli", "train a learned estimator (and its refiner) on synthetic data"),
    "profile": ("cellpose6d.eval.cli", "accuracy-vs-latency profiling and refinement studies"),
    "calibrate": ("cellpose6d.calibrate.cli", "calibrate the cell: camera intrinsics, hand-eye, depth registration"),
    "export-onnx": ("cellpose6d.apps.export_onnx", "export the learned networks for the onnxruntime backend"),
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="cellpose6d", description="6D pose + grasps for a robot bin-picking cell")
    sub = parser.add_subparsers(dest="command", required=True)
    # Only the chosen subcommand's module is imported (keeps `--help` fast, torch unloaded).
    name = next((a for a in argv if not a.startswith("-")), None)
    for cmd, (mod, help_) in COMMANDS.items():
        p = sub.add_parser(cmd, help=help_)
        if cmd == name:
            module = importlib.import_module(mod)
            module.add_arguments(p)
            p.set_defaults(_run=module.run)
    args = parser.parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except CellPoseError as e:
        print(f"cellpose6d {args.command}: error: {type(e).__name__}: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

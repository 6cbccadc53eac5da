"""Shared command-line plumbing of the apps: pipeline config from flags."""
from __future__ import annotations

import argparse
from pathlib import Path

from ..config import PipelineConfig
from ..errors import OutputError


def add_stage_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None, help="pipeline config YAML (default: the product default)")
    p.add_argument("--estimator", default=None, help="estimator registry name (e.g. fpfh, pixelfusion-depth)")
    p.add_argument("--refiner", default=None, help="refiner registry name (none, icp-p2p, icp-p2l, kiss, learned)")
    p.add_argument("--device", default=None, help="torch device for learned stages (cpu, cuda)")


def check_output(path: str | Path, kind: str, overwrite: bool = False) -> Path:
    """Check an output path before any work starts (OutputError otherwise): ``kind="file"``:
    not a folder, its parent not a file, and not existing unless ``overwrite``;
    ``kind="dir"``: not an existing file, no parent that is a file."""
    p = Path(path)
    for parent in p.parents:
        if parent.exists():
            if not parent.is_dir():
                raise OutputError(f"output {p}: {parent} is a file; expected a folder to write into")
            break
    if kind == "file":
        if p.is_dir():
            raise OutputError(f"output {p} is a folder; expected a file path")
        if p.exists() and not overwrite:
            raise OutputError(f"output {p} exists; expected a new path (or pass --overwrite)")
    elif p.exists() and not p.is_dir():
        raise OutputError(f"output {p} is a file; expected a folder (new or existing)")
    return p


def config_from_args(args: argparse.Namespace, masks: str | None = None) -> PipelineConfig:
    cfg = PipelineConfig.from_yaml(args.config) if args.config else PipelineConfig.product_default()
    if masks == "gt":
        cfg = cfg.replace(segmenter="gt")
    elif masks == "auto" and cfg.segmenter.name in ("gt", "given"):
        cfg = cfg.replace(segmenter="auto")  # the pipeline's own segmentation
    if args.estimator:
        cfg = cfg.replace(estimator=args.estimator)
    if args.refiner:
        cfg = cfg.replace(refiner=args.refiner)
    if args.device:
        cfg.device = args.device
    return cfg

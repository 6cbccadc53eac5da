"""Shared command-line plumbing of the apps: pipeline config from flags."""
from __future__ import annotations

import argparse

from ..config import PipelineConfig


def add_stage_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None, help="pipeline config YAML (default: the product default)")
    p.add_argument("--estimator", default=None, help="estimator registry name (e.g. fpfh, pixelfusion-depth)")
    p.add_argument("--refiner", default=None, help="refiner registry name (none, icp-p2p, icp-p2l, kiss, learned)")
    p.add_argument("--device", default=None, help="torch device for learned stages (cpu, cuda)")


def config_from_args(args: argparse.Namespace, masks: str | None = None) -> PipelineConfig:
    cfg = PipelineConfig.from_yaml(args.config) if args.config else PipelineConfig.product_default()
    if masks == "gt":
        cfg = cfg.replace(segmenter="gt")
    elif masks == "auto":
        cfg = cfg.replace(segmenter="classical")
    if args.estimator:
        cfg = cfg.replace(estimator=args.estimator)
    if args.refiner:
        cfg = cfg.replace(refiner=args.refiner)
    if args.device:
        cfg.device = args.device
    return cfg

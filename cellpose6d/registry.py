"""Name -> factory for each stage kind. A new estimator/refiner is one module plus one line here.

Factories are given as ``"module:attr"`` strings so that importing the registry does not
import torch or open3d; they are imported on first use.
"""
from __future__ import annotations

import importlib
from typing import Any, Callable

from .errors import ConfigError

SEGMENTERS: dict[str, str] = {
    "gt": "cellpose6d.segment.masks:GivenMasksSegmenter",
    "given": "cellpose6d.segment.masks:GivenMasksSegmenter",
    "classical": "cellpose6d.segment.classical:ClassicalSegmenter",
}
ESTIMATORS: dict[str, str] = {
    "fpfh": "cellpose6d.estimate.fpfh:FPFHRansacEstimator",
    "pixelfusion-rgbd": "cellpose6d.estimate.pixelfusion:PixelFusionEstimator.rgbd",
    "pixelfusion-depth": "cellpose6d.estimate.pixelfusion:PixelFusionEstimator.depth",
    "cgaf-rgbd": "cellpose6d.estimate.cgaf:CGAFEstimator.rgbd",
    "cgaf-depth": "cellpose6d.estimate.cgaf:CGAFEstimator.depth",
    "dmg6d-depth": "cellpose6d.estimate.dmg6d:DMG6DEstimator.depth",
    "gfanet-rgbd": "cellpose6d.estimate.gfanet:GFANetEstimator.rgbd",
}
REFINERS: dict[str, str] = {
    "none": "cellpose6d.refine.base:NoRefiner",
    "icp-p2p": "cellpose6d.refine.icp_open3d:Open3DICPRefiner.point_to_point",
    "icp-p2l": "cellpose6d.refine.icp_open3d:Open3DICPRefiner.point_to_plane",
    "icp-multiscale": "cellpose6d.refine.icp_open3d:Open3DICPRefiner.multi_scale",
    "kiss": "cellpose6d.refine.icp_kiss:KissICPRefiner",
    "learned": "cellpose6d.refine.learned:LearnedRefiner",
    "chain": "cellpose6d.refine.chain:ChainRefiner",
}

KINDS = {"segmenter": SEGMENTERS, "estimator": ESTIMATORS, "refiner": REFINERS}


def resolve(kind: str, name: str) -> Callable[..., Any]:
    """The factory registered as ``name`` for stage ``kind``; ConfigError lists the known names."""
    table = KINDS.get(kind)
    if table is None:
        raise ConfigError(f"unknown stage kind {kind!r}; expected one of {sorted(KINDS)}")
    if name not in table:
        raise ConfigError(f"unknown {kind} {name!r}; registered: {sorted(table)}")
    mod_name, attr = table[name].split(":")
    obj: Any = importlib.import_module(mod_name)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


def create(kind: str, name: str, **params: Any) -> Any:
    """Instantiate stage ``name`` of ``kind`` with its parameters (a dict from the config)."""
    return resolve(kind, name)(**params)

"""Name -> factory for each stage kind. A new estimator/refiner is one module plus one line here.

Factories are given as ``"module:attr"`` strings so that importing the registry does not
import torch or open3d; they are imported on first use.
"""
from __future__ import annotations

import importlib
import inspect
from typing import Any, Callable

from .errors import ConfigError

SEGMENTERS: dict[str, str] = {
    "gt": "cellpose6d.segment.masks:GivenMasksSegmenter",
    "given": "cellpose6d.segment.masks:GivenMasksSegmenter",
    "classical": "cellpose6d.segment.classical:ClassicalSegmenter",
    "auto": "cellpose6d.segment.auto:AutoSegmenter",
    "centervote-rgbd": "cellpose6d.segment.centervote:CenterVoteSegmenter.rgbd",
    "centervote-depth": "cellpose6d.segment.centervote:CenterVoteSegmenter.depth",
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
    "learned-global": "cellpose6d.refine.learned:LearnedRefiner.global_head",
    "chain": "cellpose6d.refine.chain:ChainRefiner",
}

KINDS = {"segmenter": SEGMENTERS, "estimator": ESTIMATORS, "refiner": REFINERS}


def resolve(kind: str, name: str) -> Callable[..., Any]:
    """The factory registered as ``name`` for stage ``kind`` (or a ``"module:attr"`` path of a
    stage outside the registry); ConfigError lists the known names."""
    table = KINDS.get(kind)
    if table is None:
        raise ConfigError(f"unknown stage kind {kind!r}; expected one of {sorted(KINDS)}")
    if name in table:
        target = table[name]
    elif ":" in name:
        target = name
    else:
        raise ConfigError(f"unknown {kind} {name!r}; registered: {sorted(table)}")
    mod_name, attr = target.split(":", 1)
    try:
        obj: Any = importlib.import_module(mod_name)
        for part in attr.split("."):
            obj = getattr(obj, part)
    except (ImportError, AttributeError) as e:
        raise ConfigError(f"{kind} {name!r}: cannot import {target!r} ({e}); expected 'package.module:Class'") from e
    return obj


def stage_class(factory: Callable[..., Any]) -> type | None:
    """The class a factory builds: the class itself, or the owner of a classmethod factory
    (``Open3DICPRefiner.point_to_plane``); None for a plain function."""
    if isinstance(factory, type):
        return factory
    owner = getattr(factory, "__self__", None)
    return owner if isinstance(owner, type) else None


def _keywords(f: Callable[..., Any]) -> tuple[set[str], bool]:
    """(keyword names of ``f``, whether it also takes ``**kwargs``)."""
    params = inspect.signature(f).parameters.values()
    names = {p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)} - {"self", "cls"}
    return names, any(p.kind == p.VAR_KEYWORD for p in params)


def accepted_params(factory: Callable[..., Any]) -> set[str] | None:
    """Parameter names a stage factory accepts: its own keywords and, where it passes
    ``**kwargs`` on, those of its class's ``__init__`` chain. None when that cannot be told
    (a function taking ``**kwargs``)."""
    names, more = _keywords(factory) if not isinstance(factory, type) else (set(), True)
    if not more:
        return names
    cls = stage_class(factory)
    if cls is None:
        return None
    for klass in cls.__mro__:
        init = vars(klass).get("__init__")
        if init is None:
            continue
        n, more = _keywords(init)
        names |= n
        if not more:
            return names
    return None


def build(what: str, factory: Callable[..., Any], params: dict[str, Any]) -> Any:
    """``factory(**params)`` for the stage or stage part ``what`` (e.g. ``"refiner 'icp-p2l'"``,
    ``"verify"``): a parameter it does not take is a ConfigError naming it and listing the
    accepted ones; so is a required one that is missing."""
    accepted = accepted_params(factory)
    unknown = sorted(set(params) - accepted) if accepted is not None else []
    if unknown:
        raise ConfigError(f"{what}: unknown parameter{'s' if len(unknown) > 1 else ''} "
                          f"{', '.join(map(repr, unknown))}; accepted: {', '.join(sorted(accepted))}")
    try:
        return factory(**params)
    except TypeError as e:
        if "multiple values for keyword argument" in str(e):
            raise ConfigError(f"{what}: {e}: the registered name fixes that parameter") from None
        if "missing" in str(e) and "required" in str(e):
            raise ConfigError(f"{what}: {e}; give it in the stage's params") from None
        raise


def create(kind: str, name: str, *, default_device: str | None = None, **params: Any) -> Any:
    """Instantiate stage ``name`` of ``kind`` with its parameters (a dict from the config),
    checked by :func:`build`. ``default_device``: given to stages whose class declares
    ``uses_device`` unless ``params`` has a ``device``."""
    factory = resolve(kind, name)
    cls = stage_class(factory)
    if default_device is not None and cls is not None and getattr(cls, "uses_device", False):
        params.setdefault("device", default_device)
    return build(f"{kind} {name!r}", factory, params)

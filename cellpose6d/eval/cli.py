"""``cellpose6d profile``: paired accuracy-vs-latency profiling of estimator x refiner
combinations on a BOP dataset, and the refinement-basin study (``--study refine-basin``).

Examples::

    cellpose6d profile --dataset DATA/ycbv --objects DATA/ycbv/models \\
        --estimators fpfh --refiners none,icp-p2p,icp-p2l,kiss --masks gt --out out/ycbv
    cellpose6d profile --study refine-basin --dataset DATA --objects builtin \\
        --refiners icp-p2p,icp-p2l,kiss --iterations 1,2,4,8,16,32 --max-frames 20 --out out/basin
    cellpose6d profile --dataset DATA --objects builtin --estimators pixelfusion-rgbd \\
        --refiners none,icp-p2l,kiss,learned,learned-global --out out/heads

``learned`` is the learned refiner's dense head, ``learned-global`` the papers' global head
(both for the pixelfusion-rgbd weights unless ``--params`` gives them another ``base``).

``--params FILE.yaml`` sets stage parameters by label; a label may also define a variant of a
registered stage (then list the label in --refiners / --estimators)::

    icp-p2l: {max_corr_rel: 0.03}                            # parameters of a listed stage
    icp-tight: {stage: icp-p2l, params: {max_corr_rel: 0.01}}  # a new label for a variant
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


from ..errors import ConfigError
from ..yamlio import read_yaml_mapping


def _csv(s: str) -> list[str]:
    return [x.strip() for x in s.split(",") if x.strip()]


def _floats(s: str) -> list[float]:
    try:
        return [float(x) for x in _csv(s)]
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {s!r}") from e


def _ints(s: str) -> list[int]:
    try:
        return [int(x) for x in _csv(s)]
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {s!r}") from e


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset", required=True, help="BOP dataset dir (or split / scene dir)")
    p.add_argument("--objects", default=None,
                   help="object library: 'builtin', a BOP models dir or a library dir (default: DATASET/models "
                        "if present, else builtin)")
    p.add_argument("--estimators", default="fpfh",
                   help="comma-separated estimator names (registry, 'module:attr', 'gt' = ground-truth poses)")
    p.add_argument("--refiners", default="none,icp-p2p,icp-p2l,kiss", help="comma-separated refiner names")
    p.add_argument("--masks", choices=["gt", "auto"], default="gt",
                   help="gt: ground-truth visible masks; auto: the pipeline's own segmentation (as predict --masks auto)")
    p.add_argument("--iterations", type=_ints, default=None,
                   help="iteration budgets for refiners that take one (ICP max_iterations, learned M), e.g. 1,2,4")
    p.add_argument("--out", required=True, help="report folder (summary.json, per_instance.csv, bop/, report.html)")
    p.add_argument("--study", choices=["refine-basin"], default=None,
                   help="refine-basin: refiners from controlled GT perturbations (estimators are replaced)")
    p.add_argument("--engine", choices=["serial", "ray"], default="serial", help="where frames run")
    p.add_argument("--address", default=None, help="Ray cluster address (default: start a local one)")
    p.add_argument("--workers", type=int, default=None, help="Ray workers (default: the cluster's CPUs)")
    p.add_argument("--max-frames", type=int, default=None, help="evenly spaced subset of at most N frames")
    p.add_argument("--seed", type=int, default=0, help="seed of every random choice (default 0)")
    p.add_argument("--resume", action="store_true", help="reuse OUT/cache.jsonl: compute only missing entries")
    p.add_argument("--visib-min", type=float, default=0.3,
                   help="headline metrics over GT instances with visib_fract >= this (default 0.3)")
    p.add_argument("--no-bop", action="store_true", help="skip VSD (the rendering metric; no AR_VSD / AR_BOP); faster")
    p.add_argument("--vsd-stride", type=int, default=1,
                   help="VSD on every N-th pixel (1 = exact BOP, default; 2 = 4x fewer render rays)")
    p.add_argument("--params", default=None, help="YAML of stage parameters by label (see module doc)")
    p.add_argument("--cell", default=None,
                   help="cell YAML (bin/table geometry for --masks auto; with it the collision / grasp stage runs)")
    p.add_argument("--config", default=None,
                   help="pipeline config YAML around the profiled estimator and refiner (verification, fallback; "
                        "default: the product default, as `cellpose6d predict`)")
    p.add_argument("--threads", type=int, default=1, help="torch threads per worker (default 1)")
    p.add_argument("--metric-workers", type=int, default=None,
                   help="serial engine: processes computing frame k's metrics while the pipeline runs frame k+1 "
                        "(0 = in the pipeline's process; default 1 if there are more CPUs than --threads, else 0)")
    p.add_argument("--device", default="cpu", help="torch device of learned stages")
    p.add_argument("--rot-levels", type=_floats, default=None, help="refine-basin rotation errors (deg)")
    p.add_argument("--trans-levels", type=_floats, default=None, help="refine-basin translation errors (m)")
    p.add_argument("--samples", type=int, default=3, help="refine-basin random perturbations per instance and level")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def load_params(path: str | None) -> dict[str, dict]:
    """label -> {"stage": name, "params": {...}} from a --params YAML."""
    if not path:
        return {}
    p = Path(path)
    data = read_yaml_mapping(p, "--params file", missing=ConfigError)
    out = {}
    for label, v in data.items():
        if v is None:
            v = {}
        if not isinstance(v, dict):
            raise ConfigError(f"--params {p}: entry {label!r} must be a mapping, got {type(v).__name__}")
        if set(v) <= {"stage", "params"} and ("stage" in v or "params" in v):
            out[str(label)] = {"stage": v.get("stage", label), "params": dict(v.get("params") or {})}
        else:
            out[str(label)] = {"stage": label, "params": dict(v)}
    return out


def _specs(names: list[str], params: dict[str, dict]):
    from .profiling.spec import StageSpec

    out = []
    for n in names:
        p = params.get(n, {"stage": n, "params": {}})
        out.append(StageSpec(p["stage"], p["params"], label=n))
    return out


def default_objects(dataset: str) -> str:
    d = Path(dataset)
    for g in (d / "models", d.parent / "models", d.parent.parent / "models"):
        if g.is_dir():
            return str(g)
    return "builtin"


def config_from_args(args: argparse.Namespace):
    from .profiling.spec import ProfileConfig

    params = load_params(args.params)
    refiners = _csv(args.refiners)
    estimators = _csv(args.estimators)
    if not refiners:
        raise ConfigError("--refiners is empty; expected e.g. none,icp-p2p")
    if not estimators:
        raise ConfigError("--estimators is empty; expected e.g. fpfh")
    seg = params.get("segmenter", {}).get("params", {})
    return ProfileConfig(
        dataset=args.dataset, objects=args.objects or default_objects(args.dataset),
        estimators=_specs(estimators, params), refiners=_specs(refiners, params), masks=args.masks,
        iterations=args.iterations, max_frames=args.max_frames, seed=args.seed, visib_min=args.visib_min,
        bop_metrics=not args.no_bop, vsd_stride=args.vsd_stride, num_threads=args.threads, cell=args.cell,
        segmenter_params=seg, device=args.device, metric_workers=args.metric_workers, pipeline=args.config)


def run(args: argparse.Namespace) -> int:
    from .profiling.run import run_profile
    from .report import key_table, markdown_table, metrics_where

    cfg = config_from_args(args)
    kw = dict(engine=args.engine, address=args.address, workers=args.workers, resume=args.resume,
              progress=not args.quiet)
    if args.study == "refine-basin":
        from .study import DEFAULT_ROT_DEG, DEFAULT_TRANS_M, basin_table, run_basin_study

        if args.estimators != "fpfh":
            print("profile: --study refine-basin replaces --estimators by GT perturbation levels", file=sys.stderr)
        res = run_basin_study(cfg, args.out, rot_deg=args.rot_levels or DEFAULT_ROT_DEG,
                              trans_m=args.trans_levels if args.trans_levels is not None else DEFAULT_TRANS_M,
                              samples=args.samples, **kw)
        print(markdown_table(basin_table(res.summary["study"])))
    else:
        res = run_profile(cfg, args.out, **kw)
        print(markdown_table(key_table(res.summary)))
    s = res.summary
    for sk in s["skipped"]:
        print(f"skipped {sk['combination']}: {sk['reason']}")
    ov = s["overhead"]
    print(f"frames {s['dataset']['n_frames']}, wall {ov['wall_s']:.1f} s, pipeline {ov['stage_s']:.1f} s, "
          f"metrics {ov['metrics_s']:.1f} s ({metrics_where(ov['metric_workers'])}, waited for "
          f"{ov['metrics_wait_s']:.1f} s), load {ov['load_s']:.1f} s; non-pipeline share "
          f"{100 * (ov['overhead_frac'] or 0):.1f} %, instrumentation {100 * (ov['instrumentation_frac'] or 0):.2f} %")
    sg = s.get("segmentation")
    if sg:
        figs = ", ".join(f"{k.replace('_', ' ')} {'–' if sg[k] is None else format(sg[k], '.3f')}"
                         for k in ("recall", "precision", "class_accuracy", "mean_iou"))
        print(f"segmentation: {figs} ({sg['n_required']} required parts)")
    print(f"report: {s['files']['report']}")
    print(json.dumps({"summary": s["files"]["summary"]}))
    return 0

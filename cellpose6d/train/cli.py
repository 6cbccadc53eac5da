"""``cellpose6d train``: train a learned crop estimator (and then its refiner).

Example (built-in parts, depth-only, 2000 synthetic frames)::

    cellpose6d train --estimator pixelfusion-depth --objects builtin --synth 2000 --out out/train/pf-depth \\
        --epochs 40 --refiner-epochs 15 --seed 0

A refiner for already trained estimator weights, here the papers' global head (registry
``learned-global``)::

    cellpose6d train --estimator pixelfusion-rgbd --refiner-for objects/weights/pixelfusion-rgbd.pt \
        --refiner-head global --objects builtin --synth 600 --look randomised --refiner-epochs 6 \
        --out out/train/pf-rgbd-global --install

Re-run with ``--resume`` to continue an interrupted run (patches, epochs and optimizer
state are reloaded from OUT).
"""
from __future__ import annotations

import argparse
import shlex
import sys

from ..errors import ConfigError


def add_arguments(p: argparse.ArgumentParser) -> None:
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--estimator",
                      help="learned estimator to train: pixelfusion-rgbd, pixelfusion-depth, cgaf-rgbd, cgaf-depth, "
                           "dmg6d-depth, gfanet-rgbd")
    what.add_argument("--segmenter", help="learned scene segmenter to train: centervote-rgbd, centervote-depth "
                                          "(with --synth N or --data BOP_DIR)")
    p.add_argument("--objects", required=True,
                   help="object library: 'builtin', a BOP models dir, a library dir, or 'toy' (two test parts)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", metavar="BOP_DIR", help="train on the GT instances of a BOP dataset folder")
    src.add_argument("--synth", type=int, metavar="N", help="render N synthetic bin-picking frames to train on")
    src.add_argument("--toy", type=int, metavar="N", help="render N toy frames (with --objects toy; smoke runs)")
    src.add_argument("--patches", metavar="NPZ", help="reuse the instance patches of an earlier run (its patches.npz; "
                                                      "same objects and crop size): skips rendering")
    p.add_argument("--init", metavar="WEIGHTS", help="warm-start the estimator from these weights (same architecture, "
                   "modality, objects and crop; layers they lack start fresh)")
    p.add_argument("--out", required=True, help="output folder (checkpoints, patches cache, log, manifest)")
    p.add_argument("--epochs", type=int, default=40, help="estimator epochs (default 40)")
    p.add_argument("--refiner-epochs", type=int, default=15, help="refiner epochs after the estimator (default 15)")
    p.add_argument("--no-refiner", action="store_true", help="train the estimator only")
    p.add_argument("--refiner-for", metavar="WEIGHTS", help="train only a refiner, on these frozen --estimator weights "
                   "(e.g. objects/weights/pixelfusion-rgbd.pt); --install adds it beside them")
    p.add_argument("--refiner-head", choices=("dense", "global"), default="dense",
                   help="with --refiner-for: dense (per-point displacements + weighted Kabsch, registry 'learned') or "
                        "global (the papers' regressed residual pose, registry 'learned-global')")
    p.add_argument("--seed", type=int, default=0, help="training seed (default 0)")
    p.add_argument("--synth-seed", type=int, default=1000, help="seed of the rendered training frames (default 1000)")
    p.add_argument("--look", choices=("default", "randomised"), default="default",
                   help="look of the rendered frames: the generator's default or randomised colours, materials, "
                        "lights, sensor strength and wider camera ranges (SynthConfig.randomised())")
    p.add_argument("--resume", action="store_true", help="continue the run in OUT")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--crop-size", type=int, default=64)
    p.add_argument("--num-points", type=int, default=256)
    p.add_argument("--refine-iters", type=int, default=2, help="refiner iterations unrolled in training")
    p.add_argument("--val-frac", type=float, default=0.1, help="fraction of scenes held out for validation")
    p.add_argument("--min-visib", type=float, default=0.3, help="skip GT instances less visible than this")
    p.add_argument("--oversample", default="", metavar="NAME=K[,NAME=K]",
                   help="draw these objects' training samples K times as often (hard parts)")
    p.add_argument("--crop-jitter", default="", metavar="SHIFT,SCALE",
                   help="training crop-box jitter: random shift up to SHIFT times the box side and log-scale "
                        "up to SCALE (default 0.08,0.12; e.g. 0.25,0.25 for Dynamic-Zoom-In-style jitter)")
    p.add_argument("--sym-loss", choices=("min-add", "adds"), default="min-add",
                   help="loss of parts with only discrete symmetries: ADD to the closest symmetric GT pose "
                        "(default) or ADD-S as in the papers")
    p.add_argument("--max-steps", type=int, default=0, help="cap on batches per epoch (0 = all)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch CPU threads (default 1: on a shared 2-core machine two OpenMP threads can run "
                        "many times slower than one; use 2 only when nothing else runs)")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--check-frames", type=int, default=12,
                   help="frames generated with a never-trained seed to measure the result on (0 = skip)")
    p.add_argument("--install", action="store_true",
                   help="copy the weights + manifest into objects/weights/ (the shipped defaults)")
    p.add_argument("--tiny", action="store_true", help="very narrow networks (smoke runs and tests only)")
    p.add_argument("--net", default="", metavar="KEY=VALUE[,KEY=VALUE]",
                   help="network settings, the papers' ablation switches: dmg6d-depth gff=false, normal_angle=false; "
                        "cgaf-rgbd/-depth graph_attention=false; gfanet-rgbd pfa=false, gfam=false, and its dense "
                        "coordinate-map head dense_head=true with pnp_points=K, pnp_refine_passes=1|2 (kept in the "
                        "checkpoint: the estimator rebuilds the same network)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (log lines only)")
    p.add_argument("--workers", type=int, default=2, help="--segmenter: processes rendering the synthetic frames")
    p.add_argument("--seg-width", type=int, default=320, help="--segmenter: network input width (px)")
    p.add_argument("--no-seg-augment", action="store_true",
                   help="--segmenter: no photometric jitter of the RGB input (hue, gains, contrast, gamma, noise)")
    p.add_argument("--seg-height", type=int, default=240, help="--segmenter: network input height (px)")
    p.add_argument("--seg-class-balance", type=float, default=0.0, metavar="ALPHA",
                   help="--segmenter: weigh the object-class loss per class by its pixel frequency to the power "
                        "-ALPHA (0.5: the square root of its rarity; 0 = unweighted, the default)")
    p.add_argument("--seg-out-stride", type=int, default=2, choices=(1, 2),
                   help="--segmenter: 1 = class logits at the input's resolution (one more decoder step; stride-1 "
                        "targets, caches cache-*-t1.npz), 2 = at half of it (the shipped network)")
    p.add_argument("--seg-fine-only", action="store_true",
                   help="--segmenter --seg-out-stride 1 --init W: train only the stride-1 branch (W's network unchanged)")
    p.add_argument("--synth-config", default=None, metavar="YAML",
                   help="--segmenter --synth: SynthConfig fields on top of the randomised look (e.g. a dataset's camera)")
    p.add_argument("--synth-cell", default=None, metavar="YAML",
                   help="--segmenter --synth: cell file whose bin / table the frames are rendered in (default: the built-in cell)")
    p.add_argument("--cache", nargs="+", default=[], metavar="NPZ",
                   help="--segmenter: cached training frames of earlier runs (OUT/cache-*.npz) to train on too")
    p.add_argument("--distractors", type=int, nargs=2, default=None, metavar=("LOW", "HIGH"),
                   help="--segmenter --synth: LOW..HIGH objects outside the library per pile (background to learn)")


def run(args: argparse.Namespace) -> int:
    from ..estimate.crops import CropConfig, resolve_device
    from .loop import TrainConfig
    from .run import DataSpec, run_training

    if args.epochs < 0 or args.refiner_epochs < 0:
        raise ConfigError("--epochs and --refiner-epochs must be >= 0")
    if args.segmenter:
        from .segmenter import run_cli

        return run_cli(args, _library(args.objects), "cellpose6d " + " ".join(shlex.quote(a) for a in sys.argv[1:]))
    resolve_device(args.device)
    library = _library(args.objects)
    data = DataSpec(synth=args.synth or 0, synth_seed=args.synth_seed, bop=args.data, toy=args.toy or 0,
                    min_visib=args.min_visib, patches=args.patches, look=args.look)
    oversample = {}
    for item in filter(None, args.oversample.split(",")):
        name, _, k = item.partition("=")
        name = name.strip()
        try:
            oversample[name] = float(k)
        except ValueError:
            raise ConfigError(f"--oversample wants NAME=K items, got {item!r}") from None
        if name not in library or oversample[name] <= 0:
            raise ConfigError(f"--oversample {item!r}: needs an object of the library and K > 0")
    cfg = TrainConfig(epochs=args.epochs, oversample=oversample, refiner_epochs=args.refiner_epochs,
                      batch_size=args.batch_size, lr=args.lr, refine_iters=args.refine_iters, seed=args.seed,
                      threads=args.threads, device=args.device, discrete_sym_loss=args.sym_loss, val_frac=args.val_frac, max_steps_per_epoch=args.max_steps, progress=not args.no_progress)
    crop = CropConfig(crop_size=args.crop_size, num_points=args.num_points)
    augment = None
    if args.crop_jitter:
        from .data import AugmentConfig

        try:
            shift, scale = (float(x) for x in args.crop_jitter.split(","))
        except ValueError:
            raise ConfigError(f"--crop-jitter wants SHIFT,SCALE (two numbers), got {args.crop_jitter!r}") from None
        if not (0 <= shift < 0.5 and 0 <= scale < 1):
            raise ConfigError(f"--crop-jitter {args.crop_jitter!r}: expected 0 <= SHIFT < 0.5 and 0 <= SCALE < 1")
        augment = AugmentConfig(shift=shift, scale=scale)
    command = "cellpose6d " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    net_kwargs = refiner_kwargs = None
    if args.tiny:
        from .toy import tiny_net_kwargs, tiny_refiner_kwargs

        net_kwargs, refiner_kwargs = tiny_net_kwargs(args.estimator), tiny_refiner_kwargs()
    if args.net:
        from ..estimate.crops import estimator_class
        from ..nn.crop_net import parse_net_settings

        net_kwargs = {**(net_kwargs or {}), **parse_net_settings(estimator_class(args.estimator)[0].network_cls,
                                                                 args.net)}
    if args.refiner_for or args.refiner_head != "dense":
        return _refiner_only(args, library, data, cfg, refiner_kwargs, command)
    m = run_training(args.estimator, library, data, args.out, cfg, crop, net_kwargs=net_kwargs,
                     refiner_kwargs=refiner_kwargs, augment=augment, resume=args.resume,
                     train_refiner_too=not args.no_refiner, command=command, check_frames=args.check_frames,
                     init_weights=args.init)
    if args.install:
        from pathlib import Path

        from .run import install_weights

        print(f"installed into {install_weights(Path(args.out), args.estimator)}")
    v = m.get("estimator_val") or {}
    print(f"trained {args.estimator}: {m['n_train_instances']} train / {m['n_val_instances']} val instances, "
          f"val ADD(-S)@0.1d {v.get('recall_0.1d', float('nan')):.3f}; weights in {args.out}")
    return 0


def _refiner_only(args, library, data, cfg, refiner_kwargs, command) -> int:
    from pathlib import Path

    from .refiner import install_refiner, run_refiner_training

    if not args.refiner_for:
        raise ConfigError("--refiner-head needs --refiner-for WEIGHTS (the trained estimator the refiner is for)")
    m = run_refiner_training(args.estimator, args.refiner_for, library, data, args.out, cfg, head=args.refiner_head,
                             refiner_kwargs=refiner_kwargs, resume=args.resume, command=command,
                             check_frames=args.check_frames)
    if args.install:
        print(f"installed into {install_refiner(Path(args.out), args.estimator, args.refiner_head)}")
    v = (m.get("refiner_val") or {}).get(f"iters_{cfg.refine_iters}", {})
    print(f"trained a {args.refiner_head}-head refiner for {args.estimator}: val ADD(-S)@0.1d after "
          f"{cfg.refine_iters} iterations {v.get('recall_0.1d', float('nan')):.3f}; weights in {args.out}")
    return 0


def _library(spec: str):
    if spec == "toy":
        from .toy import toy_library

        return toy_library()
    from ..objects.library import load_library

    return load_library(spec, with_grasps=False)

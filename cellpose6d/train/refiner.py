"""Train a learned refiner, either head, on a frozen, already trained estimator
(``cellpose6d train --estimator NAME --refiner-for WEIGHTS [--refiner-head global]``).

Steps, all in ``out_dir``:

1. ``patches.npz``: instance patches of the training frames (as ``run_training``), cut with
   the estimator's own crop settings; reused on ``resume``.
2. ``{name}.pt``: a copy of the frozen estimator weights (the refiner's meta names it).
3. ``{name}-refiner.pt`` (dense head) or ``{name}-refiner-global.pt`` (global head): the
   refiner, trained on the estimator's features. Half of each batch starts from the
   estimator's own poses on the training frames (where they lie in the refiner's basin),
   the other half from perturbed ground truth (``TrainConfig.refiner_est_frac``).
4. ``manifest.json``: command, seed, data, sizes, validation figures after 0/1/2/4
   iterations and the check on fresh generated frames (seed CHECK_SEED) of the estimator
   and the refiner through ``refine()`` with its guards (fit, verify).

``install_refiner`` copies the refiner into ``objects/weights/`` and records its manifest
in ``{name}.manifest.json`` under ``refiner_global`` (or ``refiner_dense``), beside the
estimator's own entries.
"""
from __future__ import annotations

import json
import platform
import shutil
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from ..errors import CheckpointError, ConfigError, DatasetError
from ..estimate.crops import repo_weights_dir
from ..objects.model import ObjectLibrary
from ..refine.learned import HEAD_SUFFIX
from ..weights import fingerprint
from .data import AugmentConfig, CropDataset, load_patches, save_patches, split_by_group, usable_patches
from .loop import Logger, ObjectTensors, TrainConfig
from .run import DataSpec, build_patches, check_samples, fit_refiner
from .validate import CHECK_SEED, evaluate_frames


def run_refiner_training(estimator: str, estimator_weights: str | Path, library: ObjectLibrary, data: DataSpec,
                         out_dir: str | Path, cfg: TrainConfig | None = None, head: str = "dense",
                         refiner_kwargs: dict[str, Any] | None = None, resume: bool = False, command: str = "",
                         check_frames: int = 12, log_echo: bool = True) -> dict[str, Any]:
    """Train a ``head`` refiner for the frozen ``estimator`` (registry name) weights; returns
    the manifest (also ``out_dir/manifest.json``). ``library`` must hold the estimator's
    objects in its order (ConfigError otherwise)."""
    from .. import registry

    if head not in HEAD_SUFFIX:
        raise ConfigError(f"refiner head must be one of {sorted(HEAD_SUFFIX)}, got {head!r}")
    cfg = cfg or TrainConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    log = Logger(out / "train.log", echo=log_echo)
    torch.set_num_threads(max(1, int(cfg.threads)))
    src = Path(estimator_weights)
    est_path = out / f"{estimator}.pt"
    if src.resolve() != est_path.resolve():
        shutil.copy2(src, est_path)
    est = registry.create("estimator", estimator, weights=est_path, device=cfg.device, num_threads=None)
    names = list(library.names)
    if names != list(est.objects):
        raise ConfigError(f"library objects {names} differ from the estimator's {est.objects} (same names, same order)")
    models = list(library)
    crop = est.crop_cfg
    t_start = time.time()
    log(f"train a {head}-head refiner for {estimator} ({src}, key {est.key}) on {data.describe()} -> {out} "
        f"(seed {cfg.seed})")
    pfile = out / "patches.npz"
    if data.patches:
        man = Path(data.patches).parent / "manifest.json"
        if man.is_file():
            data.source = json.loads(man.read_text()).get("data", "")
        patches = load_patches(data.patches)
    elif resume and pfile.is_file():
        patches = load_patches(pfile)
    else:
        patches = build_patches(data, library, crop, keep_rgb=True, progress=cfg.progress)
        if not patches:
            raise DatasetError(f"{data.describe()} has no visible instance of {names}")
        save_patches(pfile, patches)
    patches, dropped = usable_patches(patches, crop)
    if not patches:
        raise DatasetError(f"{data.describe()}: no instance patch has {crop.min_points} usable points")
    tr, va = split_by_group(patches, cfg.val_frac)
    log(f"{len(tr)} train / {len(va)} val instance patches ({dropped} with too few points dropped)")
    train_ds = CropDataset(tr, crop, est.modality, AugmentConfig(), seed=cfg.seed)
    val_ds = CropDataset(va, crop, est.modality, None) if va else None
    objs = ObjectTensors.from_models(models)

    ref, ref_path, val = fit_refiner(est, estimator, est_path, models, train_ds, val_ds, objs, cfg, out, head=head,
                                     refiner_kwargs=refiner_kwargs, resume=resume, log=log, command=command)
    manifest: dict[str, Any] = {
        "estimator": estimator, "head": head, "command": command, "seed": cfg.seed, "data": data.describe(),
        "objects": names, "n_train_instances": len(tr), "n_val_instances": len(va), "train_config": asdict(cfg),
        "estimator_weights": est_path.name, "estimator_sha256_16": est.key,
        "refiner_weights": ref_path.name, "refiner_size_mb": ref_path.stat().st_size / 1e6,
        "refiner_sha256_16": fingerprint(ref_path), "refiner_val": val,
        "torch": torch.__version__, "python": platform.python_version()}
    samples = check_samples(data, library, check_frames)
    if samples is not None:
        res = evaluate_frames(est, {ref.name: ref}, library, samples, data.min_visib)
        manifest["check"] = {"frames": check_frames, "seed": CHECK_SEED, "source": "toy" if data.toy else "synth",
                             "look": "randomised" if data.synth_config() is not None else "default",
                             "min_visib": data.min_visib, "results": res}
        log(f"check on {check_frames} fresh frames (seed {CHECK_SEED}): ADD(-S)@0.1d " +
            ", ".join(f"{k} {v['add(s)_0.1d']:.3f}" for k, v in res.items()))
    manifest["train_time_s"] = time.time() - t_start
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    log(f"done in {manifest['train_time_s']:.0f} s; manifest {out / 'manifest.json'}")
    return manifest


def install_refiner(out_dir: Path, estimator: str, head: str, dest: Path | None = None) -> Path:
    """Copy ``{estimator}-refiner[-global].pt`` from a ``run_refiner_training`` folder into
    ``dest`` (default objects/weights/) and record its manifest under ``refiner_{head}`` in
    ``{estimator}.manifest.json`` there (created when absent). The estimator weights in
    ``dest`` must be those the refiner was trained on (CheckpointError, nothing copied);
    where ``dest`` has none, they are copied too."""
    dest = Path(dest) if dest is not None else repo_weights_dir()
    dest.mkdir(parents=True, exist_ok=True)
    man = json.loads((out_dir / "manifest.json").read_text())
    if man.get("head") != head or man.get("estimator") != estimator:
        raise ConfigError(f"{out_dir}: holds a {man.get('head')!r}-head refiner of {man.get('estimator')!r}, "
                          f"not a {head!r}-head one of {estimator!r}")
    est = dest / man["estimator_weights"]
    if not est.is_file():
        shutil.copy2(out_dir / man["estimator_weights"], est)
    elif fingerprint(est) != man["estimator_sha256_16"]:
        raise CheckpointError(f"{est} is not the estimator the refiner in {out_dir} was trained on "
                              f"({fingerprint(est)} != {man['estimator_sha256_16']}); nothing installed")
    shutil.copy2(out_dir / man["refiner_weights"], dest / man["refiner_weights"])
    target = dest / f"{estimator}.manifest.json"
    whole = json.loads(target.read_text()) if target.is_file() else {}
    whole[f"refiner_{head}"] = man
    target.write_text(json.dumps(whole, indent=2))
    return dest

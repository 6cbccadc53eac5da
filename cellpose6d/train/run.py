"""End-to-end training of a learned estimator + its refiner (what ``cellpose6d train`` runs).

Steps, all in ``out_dir``:

1. ``patches.npz``: instance patches of the training frames (synthetic renders, a BOP
   folder or the toy set); reused on ``resume``.
2. ``{name}.pt``: the estimator (best validation epoch), ``{name}_last.pt`` resume state.
3. ``{name}-refiner.pt``: the refiner trained on the frozen estimator's features.
4. ``manifest.json``: command, seed, data, sizes, final validation figures; ``train.log``.

The output names match the default weight names, so copying ``{name}.pt`` and
``{name}-refiner.pt`` to ``objects/weights/`` makes them the shipped defaults.
"""
from __future__ import annotations

import inspect
import json
import platform
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from ..errors import CheckpointError, ConfigError, DatasetError
from ..estimate.crops import CropConfig, estimator_class, repo_weights_dir
from ..nn.crop_net import declared_settings
from ..objects.model import ObjectLibrary
from ..refine.learned import HEAD_SUFFIX, LearnedRefiner, PoseRefineNet
from ..weights import FORMAT_ESTIMATOR, FORMAT_REFINER, fingerprint, load_checkpoint
from .data import (AugmentConfig, CropDataset, load_patches, patches_from_samples, save_patches, split_by_group,
                   usable_patches)
from .loop import Logger, ObjectTensors, TrainConfig, evaluate_refiner, train_estimator, train_refiner
from .validate import CHECK_SEED, evaluate_frames


LOOKS = ("default", "randomised")


@dataclass
class DataSpec:
    """Where the training frames come from: ``synth`` frames rendered with ``synth_seed``, a
    BOP folder ``bop``, or ``toy`` frames of the toy parts. ``min_visib``: GT instances less
    visible than this are skipped."""

    synth: int = 0
    synth_seed: int = 1000
    bop: str | None = None
    toy: int = 0
    min_visib: float = 0.3
    patches: str | None = None   # an earlier run's patches.npz (its frames; rendering skipped)
    source: str = ""             # what the reused patches were made from (filled from their manifest)
    look: str = "default"        # synthetic frames: "default" or "randomised" (SynthConfig.randomised())

    def synth_config(self):
        """The generator config of the synthetic frames (None = the generator's default)."""
        if self.look not in LOOKS:
            raise ConfigError(f"synthetic look must be one of {LOOKS}, got {self.look!r}")
        if self.look == "randomised" or (self.patches and "randomised look" in self.source):
            from ..data.synth.config import SynthConfig

            return SynthConfig.randomised()
        return None

    def describe(self) -> str:
        if self.patches:
            return f"patches {self.patches}" + (f" ({self.source})" if self.source else "")
        if self.bop:
            return f"BOP folder {self.bop}"
        if self.toy:
            return f"{self.toy} toy frames (seed {self.synth_seed})"
        look = ", randomised look" if self.look == "randomised" else ""
        return f"{self.synth} synthetic frames (iter_synth_frames, seed {self.synth_seed}{look})"


def build_patches(spec: DataSpec, library: ObjectLibrary, crop: CropConfig, keep_rgb: bool, progress: bool):
    index = {m.obj_id: i for i, m in enumerate(library)}
    if spec.bop:
        from ..data.bop import BopDataset

        ds = BopDataset(spec.bop, load_rgb=keep_rgb)
        return patches_from_samples(ds.samples(), index, crop, spec.min_visib, keep_rgb, progress, len(ds))
    if spec.toy:
        from .toy import toy_samples

        return patches_from_samples(toy_samples(library, spec.toy, spec.synth_seed), index, crop, spec.min_visib,
                                    keep_rgb, progress, spec.toy)
    if spec.synth <= 0:
        raise ConfigError("no training data: give --data BOP_DIR or --synth N (N > 0)")
    from ..data.synth.generator import iter_synth_frames

    return patches_from_samples(iter_synth_frames(library, spec.synth, seed=spec.synth_seed, config=spec.synth_config()),
                                index, crop, spec.min_visib, keep_rgb, progress, spec.synth, desc="render+patch")


def check_samples(data: DataSpec, library: ObjectLibrary, n: int) -> list | None:
    """The manifest's check frames: ``n`` frames of the training generator rendered with
    CHECK_SEED (never a training seed); None for BOP folders (nothing to regenerate)."""
    toy, synth = bool(data.toy), bool(data.synth)
    if data.patches:   # reused patches: regenerate from the generator they were made with
        toy, synth = "toy" in data.source, "synthetic" in data.source
    if n <= 0 or data.bop or not (toy or synth):
        return None
    if toy:
        from .toy import toy_samples

        return toy_samples(library, n, CHECK_SEED)
    from ..data.synth.generator import iter_synth_frames

    return list(iter_synth_frames(library, n, seed=CHECK_SEED, config=data.synth_config()))


def run_check(est, ref, library: ObjectLibrary, data: DataSpec, n: int) -> dict[str, Any] | None:
    """Frame-level ADD(-S) of the estimator (and refiner) on the check frames (GT masks)."""
    samples = check_samples(data, library, n)
    if samples is None:
        return None
    res = evaluate_frames(est, {"learned": ref} if ref is not None else {}, library, samples, data.min_visib)
    source = "toy" if (data.toy or "toy" in data.source) else "synth"
    look = "randomised" if data.synth_config() is not None else "default"
    return {"frames": n, "seed": CHECK_SEED, "source": source, "look": look, "min_visib": data.min_visib,
            "results": res}


def install_weights(out_dir: Path, estimator: str, dest: Path | None = None) -> Path:
    """Copy ``{estimator}.pt``, ``{estimator}-refiner.pt`` and the manifest (as
    ``{estimator}.manifest.json``) into ``dest`` (default: the repo's objects/weights/)."""
    import shutil

    dest = Path(dest) if dest is not None else repo_weights_dir()
    dest.mkdir(parents=True, exist_ok=True)
    for name in (f"{estimator}.pt", f"{estimator}-refiner.pt"):
        if (out_dir / name).is_file():
            shutil.copy2(out_dir / name, dest / name)
    shutil.copy2(out_dir / "manifest.json", dest / f"{estimator}.manifest.json")
    return dest


def run_training(estimator: str, library: ObjectLibrary, data: DataSpec, out_dir: str | Path,
                 cfg: TrainConfig | None = None, crop: CropConfig | None = None,
                 net_kwargs: dict[str, Any] | None = None, refiner_kwargs: dict[str, Any] | None = None,
                 augment: AugmentConfig | None = None, resume: bool = False, train_refiner_too: bool = True,
                 command: str = "", log_echo: bool = True, check_frames: int = 12,
                 init_weights: str | Path | None = None) -> dict[str, Any]:
    """Train ``estimator`` (a registry name) for ``library``'s objects; returns the manifest
    (also written to ``out_dir/manifest.json``). ``check_frames`` > 0: evaluate the result on
    that many freshly generated frames (seed CHECK_SEED) through estimate()/refine().
    ``init_weights``: warm-start from an estimator checkpoint of the same architecture,
    modality, objects and crop (layers it lacks, e.g. a new head, start fresh)."""
    cfg = cfg or TrainConfig()
    crop = crop or CropConfig()
    augment = augment or AugmentConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    log = Logger(out / "train.log", echo=log_echo)
    torch.set_num_threads(max(1, int(cfg.threads)))
    cls, modality = estimator_class(estimator)
    models = list(library)
    if not models:
        raise ConfigError("the object library is empty")
    names = [m.name for m in models]
    if crop.depth_window_m <= 0:
        crop = CropConfig(**{**asdict(crop), "depth_window_m": float(max(m.diameter for m in models))})
    t_start = time.time()
    log(f"train {estimator} for {names} on {data.describe()} -> {out} (seed {cfg.seed})")

    pfile = out / "patches.npz"
    if data.patches:
        src = Path(data.patches)
        man = src.parent / "manifest.json"
        if man.is_file():
            data.source = json.loads(man.read_text()).get("data", "")
        patches = load_patches(src)
        if any(p.obj_index >= len(models) for p in patches):
            raise DatasetError(f"{src}: patches refer to more objects than the library's {len(models)}")
        if modality == "rgbd" and patches[0].rgb is None:
            raise DatasetError(f"{src}: patches have no RGB (made for a depth-only run); rgbd training needs RGB")
        if not (resume and pfile.is_file()):
            import shutil

            shutil.copy2(src, pfile)
        log(f"reusing {len(patches)} instance patches from {src}")
    elif resume and pfile.is_file():
        patches = load_patches(pfile)
        log(f"loaded {len(patches)} cached instance patches")
    else:
        # RGB is kept for depth-only runs too, so that the other modality can reuse the patches.
        patches = build_patches(data, library, crop, keep_rgb=True, progress=cfg.progress)
        if not patches:
            raise DatasetError(f"{data.describe()} has no visible instance of {names}")
        save_patches(pfile, patches)
        log(f"{len(patches)} instance patches from {data.describe()}")
    patches, dropped = usable_patches(patches, crop)
    if dropped:
        log(f"dropped {dropped} patches with fewer than {crop.min_points} usable points")
    if not patches:
        raise DatasetError(f"{data.describe()}: no instance patch has {crop.min_points} usable points")
    tr, va = split_by_group(patches, cfg.val_frac)
    counts = {n: int(sum(p.obj_index == i for p in tr)) for i, n in enumerate(names)}
    log(f"train {len(tr)} / val {len(va)} instances; per object {counts}")
    train_ds = CropDataset(tr, crop, modality, augment, seed=cfg.seed)
    val_ds = CropDataset(va, crop, modality, None) if va else None
    objs = ObjectTensors.from_models(models)

    torch.manual_seed(cfg.seed)
    net_kwargs = {"num_objects": len(models), "num_points": crop.num_points, "crop_size": crop.crop_size,
                  "in_channels": 3, **declared_settings(cls.network_cls), **default_net_kwargs(cls.network_cls, models),
                  **(net_kwargs or {})}   # settings explicit: a later change of a default cannot rebuild another net
    net = cls.network_cls(**net_kwargs)
    # a dense-map head (GFA-Net's) trains on every mask pixel: the crops carry the depth and mask maps
    train_ds.dense_targets = bool(getattr(net, "dense_head", False))
    if init_weights is not None:
        warm_start(net, Path(init_weights), cls.arch_name, modality, names, crop, log)
    meta = {"format": FORMAT_ESTIMATOR, "architecture": cls.arch_name, "network_class": cls.network_cls.__name__,
            "estimator": estimator, "modality": modality, "objects": names, "object_ids": [m.obj_id for m in models],
            "diameters": [float(m.diameter) for m in models], "net_kwargs": net_kwargs, "crop": asdict(crop),
            "augment": asdict(augment), "data": asdict(data), "seed": cfg.seed, "command": command}
    est_path = out / f"{estimator}.pt"
    est_meta = train_estimator(net, meta, train_ds, val_ds, objs, cfg, est_path, resume=resume, log=log)
    est = cls(weights=est_path, modality=modality, device=cfg.device, num_threads=None)
    manifest: dict[str, Any] = {
        "estimator": estimator, "command": command, "seed": cfg.seed, "data": data.describe(), "objects": names,
        "n_train_instances": len(tr), "n_val_instances": len(va), "train_config": asdict(cfg), "crop": asdict(crop),
        "net_settings": {k: net_kwargs.get(k, v) for k, v in declared_settings(cls.network_cls).items()},
        "augment": asdict(augment),
        "estimator_weights": est_path.name, "estimator_sha256_16": est.key,
        "estimator_size_mb": est_path.stat().st_size / 1e6,
        "estimator_val": (est_meta.get("metrics") or {}).get("val"),
        "init_weights": None if init_weights is None else {"path": str(init_weights),
                                                           "sha256_16": fingerprint(Path(init_weights))},
        "torch": torch.__version__, "python": platform.python_version()}

    if train_refiner_too:
        ref, ref_path, final = fit_refiner(est, estimator, est_path, models, train_ds, val_ds, objs, cfg, out,
                                           refiner_kwargs=refiner_kwargs, resume=resume, log=log, command=command)
        manifest.update({"refiner_weights": ref_path.name, "refiner_size_mb": ref_path.stat().st_size / 1e6,
                         "refiner_sha256_16": fingerprint(ref_path), "refiner_val": final})
    else:
        ref = None
    check = run_check(est, ref, library, data, check_frames)
    if check is not None:
        manifest["check"] = check
        log("check on %d fresh frames (seed %d): ADD(-S)@0.1d %s" % (
            check_frames, CHECK_SEED, ", ".join(f"{k} {v['add(s)_0.1d']:.3f}" for k, v in check["results"].items())))
    manifest["train_time_s"] = time.time() - t_start
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    log(f"done in {manifest['train_time_s']:.0f} s; manifest {out / 'manifest.json'}")
    return manifest


def fit_refiner(est, estimator: str, est_path: Path, models: list, train_ds, val_ds, objs, cfg: TrainConfig,
                out: Path, *, head: str = "dense", refiner_kwargs: dict | None = None, resume: bool = False,
                log, command: str) -> tuple[LearnedRefiner, Path, dict | None]:
    """Train a ``head`` refiner on the frozen estimator ``est`` (weights ``est_path``) and
    save it as ``out/{estimator}-{suffix}.pt``; returns the loaded refiner, its path and its
    validation ADD(-S) figures after 0/1/2/4 iterations (None without validation data)."""
    names = [m.name for m in models]
    torch.manual_seed(cfg.seed + 1)
    rk = {"num_objects": len(models), "emb_dim": int(est.net.emb_dim), **(refiner_kwargs or {}), "head": head}
    refnet = PoseRefineNet(**rk)
    rmeta = {"format": FORMAT_REFINER, "architecture": "pose-refine-net", "objects": names,
             "base_estimator": estimator, "base_weights": est_path.name, "base_key": est.key, "net_kwargs": rk,
             "iterations": cfg.refine_iters, "seed": cfg.seed, "command": command}
    ref_path = out / f"{estimator}-{HEAD_SUFFIX[head]}.pt"
    train_refiner(refnet, est.net, rmeta, train_ds, val_ds, objs, cfg, ref_path, resume=resume, log=log)
    ref = LearnedRefiner(weights=ref_path, head=head, device=cfg.device, num_threads=None)
    val = None
    if val_ds is not None:
        val = evaluate_refiner(ref.net, est.net, val_ds, objs, names, (0, 1, 2, 4), batch_size=cfg.batch_size,
                               device=cfg.device, seed=cfg.seed)
        log("val ADD(-S)@0.1d after 0/1/2/4 refiner iterations: " +
            " / ".join(f"{val[f'iters_{m}']['recall_0.1d']:.3f}" for m in (0, 1, 2, 4)))
    return ref, ref_path, val


def default_net_kwargs(network_cls: type, models: list) -> dict[str, Any]:
    """Library-dependent network defaults (JSON-serialisable; they go into the checkpoint
    meta): networks with a correspondence head pose the parts without symmetries by it
    (``coord_objects``); keypoint-voting networks get each object's library keypoints
    (``keypoints``: per object a (Kp, 3) list, m; objects without keypoints get 8 farthest
    point samples of their surface points) and centre keypoints (``keypoint_centres``)."""
    params = inspect.signature(network_cls.__init__).parameters
    kw: dict[str, Any] = {}
    if "coord_objects" in params:
        kw["coord_objects"] = [i for i, m in enumerate(models) if not m.adds_symmetric]
    if "coord_boxes" in params:   # per-object [min, max] of the object coordinates (m): normalised targets
        import numpy as np

        kw["coord_boxes"] = [np.stack([np.asarray(m.points if len(m.points) else m.mesh.vertices, float).min(0),
                                       np.asarray(m.points if len(m.points) else m.mesh.vertices, float).max(0)]
                                      ).tolist() for m in models]
    if "keypoints" in params:
        import numpy as np

        from ..geometry.sampling import farthest_point_sampling

        kps = []
        for m in models:
            k = np.asarray(m.keypoints, dtype=float).reshape(-1, 3)
            if len(k) == 0:
                pts = np.asarray(m.points if len(m.points) else m.mesh.vertices, dtype=float)
                k = pts[farthest_point_sampling(pts, min(8, len(pts)))]
            kps.append(k.tolist())
        kw["keypoints"] = kps
        if "keypoint_centres" in params:
            kw["keypoint_centres"] = [np.asarray(m.keypoint_centre, dtype=float).tolist() for m in models]
    return kw


def warm_start(net: torch.nn.Module, path: Path, arch: str, modality: str, names: list[str], crop: CropConfig,
               log) -> None:
    """Load ``path``'s estimator weights into ``net`` where the layers match (CheckpointError
    when the checkpoint is for another architecture, modality, object list or crop)."""
    blob = load_checkpoint(path)
    meta = blob.get("meta") or {}
    theirs = {"architecture": meta.get("architecture"), "modality": meta.get("modality"),
              "objects": meta.get("objects"), "crop_size": (meta.get("crop") or {}).get("crop_size"),
              "num_points": (meta.get("crop") or {}).get("num_points")}
    ours = {"architecture": arch, "modality": modality, "objects": names, "crop_size": crop.crop_size,
            "num_points": crop.num_points}
    bad = {k: (theirs[k], ours[k]) for k in ours if theirs[k] != ours[k]}
    if bad:
        raise CheckpointError(f"{path}: cannot warm-start from it: " +
                              "; ".join(f"{k} is {a!r}, this run needs {b!r}" for k, (a, b) in bad.items()))
    try:
        res = net.load_state_dict(blob["state_dict"], strict=False)
    except RuntimeError as e:  # same names, other shapes (other widths)
        raise CheckpointError(f"{path}: layer shapes differ from this network's: {e}") from None
    if res.unexpected_keys:
        raise CheckpointError(f"{path}: layers this network does not have: {res.unexpected_keys[:5]}")
    log(f"warm start from {path}" + (f"; new layers: {sorted({k.split('.')[0] for k in res.missing_keys})}"
                                     if res.missing_keys else ""))

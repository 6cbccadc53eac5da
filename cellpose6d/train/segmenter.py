"""Training of the centre-voting scene segmenter (``cellpose6d train --segmenter centervote-rgbd ...``).

Data: synthetic bin scenes with the randomised look (:meth:`SynthConfig.randomised`; a YAML of
SynthConfig fields on top, a cell file and distractors are options), or a BOP dataset's GT
visible masks. Every frame is turned once into the network input at
``input_size`` and its targets at half that resolution (class per pixel; offset to the
instance centre: mean pixel of the visible mask, median measured depth), cached as
``OUT/cache-*.npz``. Synthetic frames are rendered by ``workers`` processes, worker ``w``
with seed ``synth_seed + w`` (so the data depend on the worker count, deterministically).

Loss: pixel-weighted cross-entropy (foreground pixels weighted so that small parts count) +
a cross-entropy over the object classes on part pixels (optionally class-balanced:
``class_balance``) + smooth-L1 of the centre offsets on foreground pixels. Adam, cosine
learning rate.
Validation: frames of unseen seeds with the training look, and with a look outside its
ranges (:func:`heldout_look_config`), scored with :mod:`cellpose6d.eval.segmentation`.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from ..cell import Cell
from ..data.bop import BopSample
from ..data.synth.config import SynthConfig, heldout_look_config
from ..errors import CheckpointError, ConfigError, InputError
from ..eval.segmentation import GTMask, SegCounts, match_frame
from ..objects.model import ObjectLibrary
from ..segment.centervote import (ARCHITECTURE, DZ_SCALE_M, FORMAT_SEGMENTER, OFFSET_SCALE_PX, CenterVoteNet,
                                  CenterVoteSegmenter, in_channels, network_input, resize_frame)
from ..weights import load_checkpoint, load_state_strict, save_checkpoint

VAL_SEED = 7100  # frames of these seeds are never trained on
HELDOUT_LOOK_SEED = 7200


@dataclass
class SegTrainConfig:
    epochs: int = 10
    batch_size: int = 8
    lr: float = 2e-3
    weight_decay: float = 1e-4
    seed: int = 0
    threads: int = 2
    input_size: tuple[int, int] = (320, 240)
    offset_weight: float = 2.0
    max_steps_per_epoch: int = 0
    progress: bool = True
    augment: bool = True  # photometric jitter of the RGB channels (augment_rgb), rgbd only
    # exponent of the object-class term's per-class weights (class_pixel_weights); 0 = unweighted
    class_balance: float = 0.0
    # a stride-1 network (out_stride 1): weight of its stride-1 class terms, and whether only its
    # stride-1 branch learns (the stride-2 network then stays exactly the initial weights')
    fine_weight: float = 1.0
    fine_only: bool = False


# ------------------------------------------------------------------------------ samples

def sample_targets(sample: BopSample, names: list[str], id_to_name: dict[int, str],
                   input_size: tuple[int, int], target_stride: int = 2) -> dict[str, np.ndarray]:
    """Cached training arrays of one frame: ``img8`` (6, h, w) uint8 (RGB, normal-angle), ``img16``
    (3, h, w) float16 (relative depth, validity, scale), ``cls`` (h/2, w/2) uint8 (0 = background,
    1 + index in ``names``), ``off`` (3, h/2, w/2) float16 (normalised du, dv, dz; 0 off parts),
    ``wpix`` (h/2, w/2) float16 (foreground pixel weight, 0 = no offset target).
    ``target_stride`` 1 adds the classes at the input's resolution for a stride-1 class head
    (``CenterVoteNet(out_stride=1)``): ``cls1`` (h, w) uint8 and ``wpix1`` (h, w) float16
    (the stride-2 weights' scale: a part of n stride-1 pixels weighs as one of n / 4 at stride 2)."""
    if target_stride not in (1, 2):
        raise InputError(f"target_stride must be 1 or 2, got {target_stride}")
    frame = sample.frame
    rgb, depth, K = resize_frame(frame, input_size)
    if rgb is None:
        rgb = np.zeros(depth.shape + (3,), np.uint8)
    x, zf = network_input(rgb, depth, K, "rgbd")
    w, h = input_size
    w2, h2 = (w + 1) // 2, (h + 1) // 2
    H, W = frame.shape
    label = np.full((H, W), -1, np.int32)
    centres = []
    for k, g in enumerate(sample.gt):
        m = g.mask_visib
        if m is None:
            raise InputError(f"frame {frame.frame_id}: ground truth without visible masks; cannot train a segmenter")
        label[m] = k
        vs, us = np.nonzero(m)
        if us.size == 0:
            centres.append(None)
            continue
        zs = frame.depth[m]
        zs = zs[zs > 0]
        zc = float(np.median(zs)) if zs.size else float("nan")
        centres.append(((us.mean() + 0.5) * w / W - 0.5, (vs.mean() + 0.5) * h / H - 0.5, zc))
    lab2 = cv2.resize(label, (w2, h2), interpolation=cv2.INTER_NEAREST)
    zg = cv2.resize(zf, (w2, h2), interpolation=cv2.INTER_NEAREST)
    cls = np.zeros((h2, w2), np.uint8)
    off = np.zeros((3, h2, w2), np.float32)
    wpix = np.zeros((h2, w2), np.float32)
    gy, gx = np.mgrid[0:h2, 0:w2]
    uu = (gx + 0.5) * (w / w2) - 0.5
    vv = (gy + 0.5) * (h / h2) - 0.5
    for k, g in enumerate(sample.gt):
        sel = lab2 == k
        n = int(sel.sum())
        if n == 0:
            continue
        cls[sel] = 1 + names.index(id_to_name[int(g.obj_id)])
        c = centres[k]
        if c is None or not np.isfinite(c[2]):
            continue
        off[0][sel] = (c[0] - uu[sel]) / OFFSET_SCALE_PX
        off[1][sel] = (c[1] - vv[sel]) / OFFSET_SCALE_PX
        off[2][sel] = (c[2] - zg[sel]) / DZ_SCALE_M
        wpix[sel] = float(np.clip(np.sqrt(100.0 / n), 0.3, 3.0))
    img8 = np.clip(np.rint(x[:6] * 255.0), 0, 255).astype(np.uint8)
    out = {"img8": img8, "img16": x[6:].astype(np.float16), "cls": cls, "off": off.astype(np.float16),
           "wpix": wpix.astype(np.float16)}
    if target_stride == 1:
        out |= _stride1_classes(label, sample, names, id_to_name, (w, h))
    return out


def _stride1_classes(label: np.ndarray, sample: BopSample, names: list[str], id_to_name: dict[int, str],
                     size: tuple[int, int]) -> dict[str, np.ndarray]:
    """``cls1`` (h, w) uint8 and ``wpix1`` (h, w) float16 of the frame's instance labels
    ``label`` (H, W) int32 (-1 = background) at ``size = (w, h)`` (nearest, as the input's depth)."""
    w, h = size
    lab1 = cv2.resize(label, (w, h), interpolation=cv2.INTER_NEAREST)
    cls1 = np.zeros((h, w), np.uint8)
    wpix1 = np.zeros((h, w), np.float32)
    for k, g in enumerate(sample.gt):
        sel = lab1 == k
        n = int(sel.sum())
        if n:
            cls1[sel] = 1 + names.index(id_to_name[int(g.obj_id)])
            wpix1[sel] = float(np.clip(np.sqrt(400.0 / n), 0.3, 3.0))
    return {"cls1": cls1, "wpix1": wpix1.astype(np.float16)}


def _stack(items: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.stack([it[k] for it in items]) for k in items[0]} if items else {}


def _synth_worker(args: tuple) -> str:
    lib_spec, n, seed, cfg_dict, cell_dict, names, input_size, path, progress, target_stride = args
    from ..data.synth.generator import iter_synth_frames
    from ..objects.library import load_library
    from .toy import toy_library

    library = toy_library() if lib_spec == "toy" else load_library(lib_spec, with_grasps=False)
    id_to_name = {int(m.obj_id): m.name for m in library}
    cfg = SynthConfig.from_dict(cfg_dict)
    cell = None if cell_dict is None else Cell.from_dict(cell_dict)
    items = [sample_targets(s, names, id_to_name, input_size, target_stride)
             for s in iter_synth_frames(library, n, seed=seed, config=cfg, cell=cell, progress=progress)]
    np.savez(path, **_stack(items))
    return path


def build_synth_cache(lib_spec: str, library: ObjectLibrary, n_frames: int, synth_seed: int, out_dir: Path,
                      input_size: tuple[int, int], workers: int = 2, config: SynthConfig | None = None,
                      cell: Cell | None = None, target_stride: int = 2) -> list[Path]:
    """Render ``n_frames`` frames of ``config`` (default: the randomised look) in ``cell`` (default:
    the built-in one) into ``out_dir/cache-s{seed}-n{n}[-{hash}][-t1].npz``, reused when present; the
    hash of the config and cell names every cache that is not the default's, ``-t1`` the caches
    with stride-1 class targets (``target_stride`` 1, :func:`sample_targets`)."""
    cfg = config or SynthConfig.randomised()
    cell_dict = None if cell is None else json.loads(json.dumps(cell.to_dict()))
    key = json.dumps([cfg.to_dict(), cell_dict], sort_keys=True, default=str)
    default = json.dumps([SynthConfig.randomised().to_dict(), None], sort_keys=True, default=str)
    tag = "" if key == default else "-" + hashlib.sha256(key.encode()).hexdigest()[:10]
    names = [m.name for m in library]
    per = [n_frames // workers + (1 if w < n_frames % workers else 0) for w in range(workers)]
    jobs, paths = [], []
    for w, n in enumerate(per):
        p = out_dir / f"cache-s{synth_seed + w}-n{n}{tag}{'-t1' if target_stride == 1 else ''}.npz"
        paths.append(p)
        if n and not p.is_file():
            jobs.append((lib_spec, n, synth_seed + w, json.loads(json.dumps(cfg.to_dict())), cell_dict, names, input_size,
                         str(p), not jobs, target_stride))  # the first worker rendering shows the progress bar
    if jobs:
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs))) as pool:
            list(pool.map(_synth_worker, jobs))
    return [p for p, n in zip(paths, per) if n]


def bop_cache(samples: Iterable[BopSample], library: ObjectLibrary, path: Path,
              input_size: tuple[int, int], target_stride: int = 2) -> Path:
    names = [m.name for m in library]
    id_to_name = {int(m.obj_id): m.name for m in library}
    items = []
    for s in tqdm(samples, desc="bop frames", unit="frame"):
        s.gt = [g for g in s.gt if int(g.obj_id) in id_to_name]
        items.append(sample_targets(s, names, id_to_name, input_size, target_stride))
    if not items:
        raise InputError("the BOP dataset has no frames to train on")
    np.savez(path, **_stack(items))
    return path


def load_cache(paths: list[Path]) -> dict[str, np.ndarray]:
    """The arrays of the caches ``paths`` concatenated along frames. Each array is read once into
    its place in the result: the memory peak is the result plus one file's array, not twice the
    result (the caches are ~1 MB per frame)."""
    files = [np.load(p) for p in paths]
    try:
        keys = list(files[0].files)
        n = []
        for f, p in zip(files, paths):
            if set(f.files) != set(keys):
                raise InputError(f"{p}: cache arrays {sorted(f.files)}, expected {sorted(keys)}")
            n.append(int(f[keys[0]].shape[0]) if keys else 0)
        out = {}
        for k in keys:
            first = files[0][k]
            arr = np.empty((sum(n),) + first.shape[1:], first.dtype)
            at = 0
            for f, m in zip(files, n):
                a = first if f is files[0] else f[k]
                if a.shape[1:] != first.shape[1:] or a.dtype != first.dtype or a.shape[0] != m:
                    raise InputError(f"cache array {k!r}: {a.shape} {a.dtype} does not stack with {first.shape} {first.dtype}")
                arr[at:at + m] = a
                at += m
                del a
            out[k] = arr
            del first
        return out
    finally:
        for f in files:
            f.close()


def class_pixel_weights(cls: np.ndarray, n_objects: int, alpha: float, clip: tuple[float, float] = (0.25, 4.0)) -> np.ndarray:
    """(n_objects,) float64 weights of the object-class term from the classes' pixel frequencies
    ``f_c`` in the targets ``cls`` (any shape, 0 = background, 1 + object index): ``w_c ~ f_c ** -alpha``,
    clipped to ``clip`` times the mean and scaled so a part pixel weighs 1 on average
    (``sum_c f_c w_c = 1``). Small parts (a nut's few pixels against a housing's) then count
    more per pixel; alpha = 0.5 weighs each class by the square root of its rarity. A class
    absent from ``cls`` gets the largest weight."""
    if alpha < 0 or n_objects < 1:
        raise InputError(f"need alpha >= 0 and n_objects >= 1, got {alpha}, {n_objects}")
    counts = np.bincount(np.asarray(cls).reshape(-1), minlength=n_objects + 1)[1:n_objects + 1].astype(np.float64)
    if counts.sum() == 0:
        return np.ones(n_objects)
    f = counts / counts.sum()
    w = np.where(f > 0, np.maximum(f, 1e-12) ** -alpha, np.inf)
    finite = w[np.isfinite(w)]
    w = np.clip(w, clip[0] * finite.mean(), clip[1] * finite.mean())
    return w / float((f * w).sum())


# ------------------------------------------------------------------------------ training

def batch_tensors(data: dict[str, np.ndarray], idx: np.ndarray, modality: str) -> tuple[torch.Tensor, ...]:
    """(x, cls, off, wpix) of the frames ``idx``; with stride-1 targets in ``data`` also
    (cls1, wpix1)."""
    img8 = torch.from_numpy(data["img8"][idx]).float() / 255.0
    img16 = torch.from_numpy(data["img16"][idx].astype(np.float32))
    x = torch.cat([img8, img16], 1) if modality == "rgbd" else torch.cat([img8[:, 3:], img16], 1)
    out = (x, torch.from_numpy(data["cls"][idx].astype(np.int64)), torch.from_numpy(data["off"][idx].astype(np.float32)),
           torch.from_numpy(data["wpix"][idx].astype(np.float32)))
    if "cls1" in data:
        out += (torch.from_numpy(data["cls1"][idx].astype(np.int64)), torch.from_numpy(data["wpix1"][idx].astype(np.float32)))
    return out


def augment_rgb(rgb: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
    """Photometric jitter of a batch ``rgb`` (B, 3, H, W) in [0, 1], per image: a hue rotation
    (a rotation about the grey axis of RGB space, any angle for half the images), per-channel
    gains, brightness, contrast about the image mean, gamma, grey for 15 %, pixel noise.

    The renders already randomise part colours and lights; this widens what a class may look
    like beyond any one renderer's palette, so the classes are learned from shape and depth.
    """
    b = rgb.shape[0]
    out = []
    axis = np.ones(3) / np.sqrt(3.0)
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    for i in range(b):
        th = rng.uniform(-np.pi, np.pi) if rng.random() < 0.5 else rng.uniform(-0.3, 0.3)
        rot = np.cos(th) * np.eye(3) + np.sin(th) * cross + (1 - np.cos(th)) * np.outer(axis, axis)
        m = rot * rng.uniform(0.85, 1.15, size=(3, 1))
        if rng.random() < 0.15:
            m = np.full((3, 3), 1.0 / 3.0)
        x = torch.einsum("ij,jhw->ihw", torch.from_numpy(m).float(), rgb[i])
        x = x * float(rng.uniform(0.6, 1.4))
        mean = x.mean()
        x = (x - mean) * float(rng.uniform(0.7, 1.3)) + mean
        x = x.clamp(0.0, 1.0) ** float(rng.uniform(0.7, 1.4))
        sigma = float(rng.uniform(0.0, 0.03))
        if sigma > 0:
            noise = torch.from_numpy(rng.standard_normal(x.shape).astype(np.float32))
            x = x + sigma * noise
        out.append(x.clamp(0.0, 1.0))
    return torch.stack(out)


def class_terms(logits: torch.Tensor, cls: torch.Tensor, wpix: torch.Tensor,
                obj_weights: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(weighted CE over background + classes, CE over the object classes on part pixels) of
    ``logits`` (B, C, h, w) against ``cls`` (B, h, w) with pixel weights ``wpix`` (B, h, w):
    the class part of :func:`segmenter_loss`, at whatever stride the targets are."""
    fgb = cls > 0
    fg = fgb.float()
    wce = 1.0 + fg * 2.0 * torch.clamp(wpix, min=0.3)
    ce = (F.cross_entropy(logits, cls, reduction="none") * wce).sum() / wce.sum()
    if fgb.any():
        obj = F.cross_entropy(logits[:, 1:].permute(0, 2, 3, 1)[fgb], cls[fgb] - 1, weight=obj_weights)
    else:
        obj = logits.sum() * 0.0
    return ce, obj


def load_init(net: CenterVoteNet, state: dict[str, torch.Tensor], where: str) -> list[str]:
    """Load ``state`` into ``net``; a stride-1 network takes a stride-2 network's weights with
    its stride-1 branch (``fine*``) left as built. Returns the parameter names not loaded;
    CheckpointError for any other mismatch."""
    if net.out_stride == 1 and not any(k.startswith("fine") for k in state):
        try:
            missing, unexpected = net.load_state_dict(state, strict=False)
        except RuntimeError as e:  # shapes differ
            raise CheckpointError(f"{where}: weights do not fit the network ({str(e).splitlines()[-1].strip()}); "
                                  "the checkpoint is for another architecture or other sizes") from e
        if unexpected or any(not k.startswith("fine") for k in missing):
            raise CheckpointError(f"{where}: weights do not fit the network (missing {missing[:3]}, "
                                  f"unexpected {unexpected[:3]}); the checkpoint is for another architecture or other sizes")
        return list(missing)
    load_state_strict(net, state, where)
    return []


def segmenter_loss(logits: torch.Tensor, off: torch.Tensor, cls: torch.Tensor, off_t: torch.Tensor,
                   wpix: torch.Tensor, offset_weight: float, class_weight: float = 1.0,
                   obj_weights: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    """Weighted CE over background + classes (background pixels weight 1, foreground 1 + 2 wpix)
    + class_weight x CE over the object classes alone on foreground pixels (the few part pixels
    would otherwise teach little beyond foreground/background; ``obj_weights`` (n_objects,):
    per-class weights of that CE, its weighted mean, :func:`class_pixel_weights`; None =
    unweighted) + offset_weight x smooth-L1 of the offsets over foreground pixels (weights wpix)."""
    ce, obj = class_terms(logits, cls, wpix, obj_weights)
    l1 = F.smooth_l1_loss(off, off_t, reduction="none", beta=0.05).sum(1)
    lo = (l1 * wpix).sum() / wpix.sum().clamp(min=1.0)
    return ce + class_weight * obj + offset_weight * lo, {"ce": float(ce.detach()), "class": float(obj.detach()),
                                                           "offset": float(lo.detach())}


def train_segmenter(name: str, library: ObjectLibrary, data: dict[str, np.ndarray], out_dir: Path,
                    cfg: SegTrainConfig, net_kwargs: dict[str, Any] | None = None,
                    meta_extra: dict[str, Any] | None = None, init: str | Path | None = None) -> Path:
    """Train ``name`` (centervote-rgbd / centervote-depth) on cached arrays; writes
    ``out_dir/{name}.pt`` (+ ``train_log.json``, ``loss.png``) and returns the weights path.
    ``init``: start from these weights (same segmenter, objects and network sizes)."""
    modality = name.split("-", 1)[1] if name.startswith(ARCHITECTURE + "-") else ""
    in_ch = in_channels(modality)
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    names = [m.name for m in library]
    net = CenterVoteNet(in_ch, len(names) + 1, **(net_kwargs or {}))
    if init is not None:
        blob = load_checkpoint(init, fmt=FORMAT_SEGMENTER, architecture=ARCHITECTURE, modality=modality)
        if blob["meta"]["objects"] != names:
            raise CheckpointError(f"{init}: weights for the objects {blob['meta']['objects']}, training {names}")
        fresh = load_init(net, blob["state_dict"], str(init))
        if fresh:
            meta_extra = (meta_extra or {}) | {"fresh_layers": sorted({k.rsplit(".", 1)[0] for k in fresh})}
    fine = net.out_stride == 1
    if fine and "cls1" not in data:
        raise InputError("a stride-1 network (out_stride 1) trains on stride-1 targets: caches built with "
                         "--seg-out-stride 1 (cache-*-t1.npz)")
    if cfg.fine_only and not fine:
        raise InputError("fine_only trains the stride-1 branch of an out_stride 1 network")
    if cfg.fine_only:
        for name_, p in net.named_parameters():
            p.requires_grad_(name_.startswith("fine"))
    n = len(data["cls"])
    steps_per_epoch = max(1, n // cfg.batch_size)
    if cfg.max_steps_per_epoch:
        steps_per_epoch = min(steps_per_epoch, cfg.max_steps_per_epoch)
    total = steps_per_epoch * cfg.epochs
    opt = torch.optim.AdamW([p for p in net.parameters() if p.requires_grad], lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=max(total, 1), pct_start=0.05)
    obj_w = None
    if cfg.class_balance > 0:
        cw = class_pixel_weights(data["cls"], len(names), cfg.class_balance)
        obj_w = torch.from_numpy(cw.astype(np.float32))
        meta_extra = (meta_extra or {}) | {"class_weights": dict(zip(names, [round(float(v), 4) for v in cw]))}
    rng = np.random.default_rng(cfg.seed)
    aug_rng = np.random.default_rng([cfg.seed, 1])  # its own stream: the batch order is the same with augment off
    history: list[dict[str, float]] = []
    bar = tqdm(total=total, desc=f"train {name}", unit="step", disable=not cfg.progress)
    t0 = time.perf_counter()
    net.train()
    if cfg.fine_only:  # the stride-2 network as loaded: its BatchNorm statistics too
        for m in (net.body, net.mix):
            m.eval()
    for epoch in range(cfg.epochs):
        perm = rng.permutation(n)
        acc = {"loss": 0.0, "ce": 0.0, "class": 0.0, "offset": 0.0} | ({"fine_ce": 0.0, "fine_class": 0.0} if fine else {})
        for s in range(steps_per_epoch):
            idx = np.sort(perm[s * cfg.batch_size:(s + 1) * cfg.batch_size])
            x, cls, off_t, wpix, *t1 = batch_tensors(data, idx, modality)
            if cfg.augment and modality == "rgbd":
                x = torch.cat([augment_rgb(x[:, :3], aug_rng), x[:, 3:]], 1)
            if not fine:
                logits, off = net(x)
                loss, parts = segmenter_loss(logits, off, cls, off_t, wpix, cfg.offset_weight, obj_weights=obj_w)
            else:
                with torch.set_grad_enabled(not cfg.fine_only):
                    f = net.features(x)
                    logits, off = net.cls(f), net.off(f)
                    loss, parts = segmenter_loss(logits, off, cls, off_t, wpix, cfg.offset_weight, obj_weights=obj_w)
                ce1, obj1 = class_terms(net.fine_logits(f, logits, x), t1[0], t1[1], obj_w)
                fine_loss = cfg.fine_weight * (ce1 + obj1)
                loss = fine_loss if cfg.fine_only else loss + fine_loss
                parts |= {"fine_ce": float(ce1.detach()), "fine_class": float(obj1.detach())}
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            acc["loss"] += float(loss.detach())
            for k, v in parts.items():
                acc[k] += v
            bar.update(1)
            bar.set_postfix(loss=f"{float(loss.detach()):.3f}")
        history.append({k: v / steps_per_epoch for k, v in acc.items()} | {"epoch": epoch + 1,
                                                                              "minutes": (time.perf_counter() - t0) / 60})
        _save(net, name, modality, names, library, cfg, net_kwargs, out_dir, history, meta_extra)
    bar.close()
    _plot_history(history, out_dir / "loss.png")
    return out_dir / f"{name}.pt"


def _save(net, name, modality, names, library, cfg, net_kwargs, out_dir, history, meta_extra) -> None:
    meta = {"format": FORMAT_SEGMENTER, "architecture": ARCHITECTURE, "modality": modality, "name": name,
            "objects": names, "obj_ids": [int(m.obj_id) for m in library],
            "input_size": list(cfg.input_size), "net_kwargs": net_kwargs or {},
            "train": dataclasses.asdict(cfg), "history": history} | (meta_extra or {})
    save_checkpoint(out_dir / f"{name}.pt", net.state_dict(), meta)
    (out_dir / "train_log.json").write_text(json.dumps(history, indent=2) + "\n")


def _plot_history(history: list[dict[str, float]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ep = [h["epoch"] for h in history]
    for k in ("loss", "ce", "class", "offset"):
        ax.plot(ep, [h.get(k, np.nan) for h in history], marker="o", label=k)
    ax.set_xlabel("epoch"); ax.set_ylabel("training loss"); ax.set_yscale("log"); ax.legend()
    fig.tight_layout(); fig.savefig(path, dpi=100); plt.close(fig)


# ------------------------------------------------------------------------------ validation

def gt_masks(sample: BopSample, id_to_name: dict[int, str]) -> list[GTMask]:
    return [GTMask(g.mask_visib, id_to_name[int(g.obj_id)], float(g.visib_fract)) for g in sample.gt
            if int(g.obj_id) in id_to_name and g.mask_visib is not None]


def evaluate_segmenter(seg: CenterVoteSegmenter, library: ObjectLibrary, samples: Iterable[BopSample],
                       progress: bool = False) -> dict[str, Any]:
    """Segmentation figures (:mod:`cellpose6d.eval.segmentation`) of ``seg`` on ``samples``."""
    id_to_name = {int(m.obj_id): m.name for m in library}
    tot = SegCounts()
    for s in tqdm(samples, desc="validate", unit="frame", disable=not progress):
        t = time.perf_counter()
        pred = seg.segment(s.frame, library)
        ms = (time.perf_counter() - t) * 1000.0
        tot.add(match_frame(pred, gt_masks(s, id_to_name), ms=ms))
    return tot.summary() | {"per_object": tot.per_object}


def validate(weights: Path, library: ObjectLibrary, modality: str, n_frames: int, progress: bool = True) -> dict[str, Any]:
    """Figures on ``n_frames`` frames of an unseen seed with the training look and on
    ``n_frames`` with the held-out look."""
    from ..data.synth.generator import iter_synth_frames

    seg = CenterVoteSegmenter(modality=modality, weights=weights)
    out = {}
    for key, seed, cfg in (("val_seen_look", VAL_SEED, SynthConfig.randomised()),
                           ("val_heldout_look", HELDOUT_LOOK_SEED, heldout_look_config())):
        r = evaluate_segmenter(seg, library, iter_synth_frames(library, n_frames, seed=seed, config=cfg), progress)
        out[key] = r | {"frames": n_frames, "seed": seed}
    return out


def run_cli(args, library: ObjectLibrary, command: str) -> int:
    """``cellpose6d train --segmenter ...`` (arguments from train/cli.py)."""
    name = args.segmenter
    if name not in ("centervote-rgbd", "centervote-depth"):
        raise ConfigError(f"--segmenter {name!r}: trainable segmenters are centervote-rgbd, centervote-depth")
    if float(getattr(args, "seg_class_balance", 0.0) or 0.0) < 0:
        raise ConfigError(f"--seg-class-balance must be >= 0, got {args.seg_class_balance}")
    extra = [Path(c) for c in getattr(args, "cache", None) or []]
    for c in extra:  # before any rendering
        if not c.is_file():
            raise ConfigError(f"--cache {c}: no such file; expected an OUT/cache-*.npz written by an earlier --segmenter run")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    size = (int(args.seg_width), int(args.seg_height))
    stride = int(getattr(args, "seg_out_stride", 2) or 2)
    if stride not in (1, 2):
        raise ConfigError(f"--seg-out-stride must be 1 or 2, got {stride}")
    if getattr(args, "seg_fine_only", False) and stride != 1:
        raise ConfigError("--seg-fine-only trains the stride-1 branch: it needs --seg-out-stride 1")
    if args.synth:
        synth, desc = SynthConfig.randomised(), "SynthConfig.randomised()"
        if getattr(args, "synth_config", None):
            synth = synth.updated_from_yaml(args.synth_config)
            desc += f" updated from {args.synth_config}"
        if getattr(args, "distractors", None):
            synth = synth.with_distractors(tuple(int(v) for v in args.distractors))
            desc += ".with_distractors(({}, {}))".format(*args.distractors)
        cell = Cell.from_yaml(args.synth_cell) if getattr(args, "synth_cell", None) else None
        if cell is not None:
            desc += f", cell {args.synth_cell}"
        paths = build_synth_cache(args.objects, library, int(args.synth), int(args.synth_seed), out, size,
                                  workers=int(args.workers), config=synth.validate(), cell=cell, target_stride=stride)
        data_desc = {"synth_frames": int(args.synth), "synth_seeds": [int(args.synth_seed) + w for w in range(int(args.workers))],
                     "synth_config": desc}
    elif args.data:
        from ..data.bop import BopDataset

        p = out / ("cache-bop-t1.npz" if stride == 1 else "cache-bop.npz")
        if not p.is_file():
            bop_cache(BopDataset(args.data).samples(), library, p, size, stride)
        paths, data_desc = [p], {"bop_dir": str(args.data)}
    else:
        raise ConfigError("--segmenter trains on --synth N or --data BOP_DIR")
    if extra:
        data_desc["extra_caches"] = [str(c) for c in extra]
    data = load_cache(paths + extra)
    cfg = SegTrainConfig(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                         threads=args.threads, input_size=size, max_steps_per_epoch=args.max_steps,
                         progress=not args.no_progress, augment=not args.no_seg_augment,
                         class_balance=float(getattr(args, "seg_class_balance", 0.0) or 0.0),
                         fine_only=bool(getattr(args, "seg_fine_only", False)))
    net_kwargs = {"widths": [8, 8, 16, 16], "dec_widths": [16, 8, 8, 8], "ppm_bins": [1]} if args.tiny else None
    if stride == 1:
        net_kwargs = (net_kwargs or {}) | {"out_stride": 1}
    t0 = time.perf_counter()
    w = train_segmenter(name, library, data, out, cfg, net_kwargs,
                        meta_extra={"command": command, "data": data_desc}, init=args.init)
    minutes = (time.perf_counter() - t0) / 60
    manifest: dict[str, Any] = {"name": name, "command": command, "seed": args.seed, "data": data_desc, "init": args.init,
                                "n_train_frames": int(len(data["cls"])), "train_minutes": round(minutes, 1),
                                "machine": f"{torch.get_num_threads()} torch threads, CPU"}
    if args.check_frames > 0:
        manifest["validation"] = validate(w, library, name.split("-", 1)[1], args.check_frames, not args.no_progress)
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    if args.install:
        import shutil

        from ..estimate.crops import repo_weights_dir

        dest = repo_weights_dir()
        shutil.copy2(w, dest / f"{name}.pt")
        shutil.copy2(out / "manifest.json", dest / f"{name}.manifest.json")
        print(f"installed into {dest}")
    v = manifest.get("validation", {}).get("val_seen_look", {})
    print(f"trained {name} on {manifest['n_train_frames']} frames in {minutes:.1f} min; "
          f"val recall {v.get('recall', float('nan')):.3f} precision {v.get('precision', float('nan')):.3f}; weights {w}")
    return 0

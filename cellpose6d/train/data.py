"""Training data for the crop networks: instance patches + an augmenting crop dataset.

Frames (synthetic from :func:`cellpose6d.data.synth.iter_synth_frames`, a BOP folder read
with :class:`cellpose6d.data.bop.BopDataset`, or the tiny toy renders of
:mod:`cellpose6d.train.toy`) are rendered/read once; each GT instance with enough visible
depth is stored as a small *patch*: the instance's square box enlarged by ``context``,
resampled to P x P px (depth nearest, 0.1 mm uint16; RGB linear; mask nearest) with the
patch's own pinhole intrinsics. Crops are cut from patches on the fly, so crop jitter,
mask erosion/dilation, depth noise and dropouts are fresh every epoch while memory stays
~55 kB per instance.

Determinism: the augmentation of item ``i`` in epoch ``e`` draws from
``np.random.default_rng([seed, e, i])``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import cv2
import numpy as np
import torch
from tqdm import tqdm

from ..errors import DatasetError
from ..estimate.crops import CropConfig, box_affine, build_crop, jitter_box, mask_box, warp

DEPTH_UNIT_M = 1e-4  # patch depth storage: 0.1 mm per uint16 step (max 6.5 m)


@dataclass
class InstancePatch:
    """depth (P, P) uint16 in 0.1 mm; rgb (P, P, 3) uint8 or None; mask (P, P) bool; K (4,)
    fx, fy, cx, cy of the patch; box (3,) the instance's crop box (cu, cv, side) in patch px;
    T_cam_obj (4, 4) m; obj_index into the network's object list; group: scene id (train/val
    split never separates views of one scene)."""

    depth: np.ndarray
    rgb: np.ndarray | None
    mask: np.ndarray
    K: np.ndarray
    box: np.ndarray
    T_cam_obj: np.ndarray
    obj_index: int
    visib_fract: float
    group: int = 0


@dataclass
class AugmentConfig:
    """Training augmentation. shift/scale: crop-box jitter (fraction of the side, log-scale);
    p_mask: probability of eroding or dilating the mask by 1..mask_px px; depth_sigma_m:
    max extra Gaussian depth noise (m, scaled by z^2); p_pixel_drop: max fraction of pixels
    dropped; max_holes / hole_radius: random elliptical holes (patch px); colour jitter."""

    shift: float = 0.08
    scale: float = 0.12
    p_mask: float = 0.5
    mask_px: int = 2
    depth_sigma_m: float = 0.0015
    p_pixel_drop: float = 0.05
    max_holes: int = 3
    hole_radius: tuple[float, float] = (2.0, 8.0)
    brightness: float = 0.25
    contrast: float = 0.25
    rgb_noise: float = 6.0

    @classmethod
    def none(cls) -> "AugmentConfig":
        return cls(shift=0.0, scale=0.0, p_mask=0.0, depth_sigma_m=0.0, p_pixel_drop=0.0, max_holes=0,
                   brightness=0.0, contrast=0.0, rgb_noise=0.0)


# ---------------------------------------------------------------------------------- patches

def extract_patch(depth: np.ndarray, rgb: np.ndarray | None, fx: float, fy: float, cx: float, cy: float,
                  mask: np.ndarray, T_cam_obj: np.ndarray, obj_index: int, visib_fract: float,
                  cfg: CropConfig, context: float = 1.5, group: int = 0) -> InstancePatch | None:
    """The patch of one instance (None when the mask has fewer than 2 * min_points pixels with depth)."""
    if int((mask & (depth > 0)).sum()) < 2 * cfg.min_points:
        return None
    box = mask_box(mask, cfg.margin)
    if box is None:
        return None
    P = int(round(cfg.crop_size * context))
    pbox = np.array([box[0], box[1], box[2] * context])
    s, bu, bv = box_affine(pbox, P)
    d = warp(depth.astype(np.float32), pbox, P, nearest=True)
    units = np.round(d / DEPTH_UNIT_M)
    units[(units < 0) | (units > 65535)] = 0
    m = warp(mask.astype(np.uint8), pbox, P, nearest=True) > 0
    return InstancePatch(
        depth=units.astype(np.uint16), rgb=None if rgb is None else warp(rgb, pbox, P), mask=m,
        K=np.array([fx * s, fy * s, s * cx + bu, s * cy + bv]),
        box=np.array([s * box[0] + bu, s * box[1] + bv, s * box[2]]),
        T_cam_obj=np.asarray(T_cam_obj, dtype=np.float64), obj_index=int(obj_index),
        visib_fract=float(visib_fract), group=int(group))


def patches_from_samples(samples: Iterable[Any], obj_index_by_id: dict[int, int], cfg: CropConfig,
                         min_visib: float = 0.3, keep_rgb: bool = True, progress: bool = False,
                         total: int | None = None, desc: str = "patches") -> list[InstancePatch]:
    """Patches of every GT instance of known objects with visib_fract >= ``min_visib``.

    ``samples`` yield objects with ``.frame`` (Frame with depth), ``.gt`` (GTInstance list:
    obj_id, T_cam_obj, mask_visib, visib_fract) and ``.scene_id`` (BopSample)."""
    out: list[InstancePatch] = []
    for s in tqdm(samples, total=total, desc=desc, unit="frame", disable=not progress):
        f = s.frame
        if f.depth is None:
            raise DatasetError("training frames need depth; the dataset has none")
        K = f.intrinsics
        rgb = f.rgb if keep_rgb else None
        for g in s.gt:
            if g.obj_id not in obj_index_by_id or g.mask_visib is None:
                continue
            vf = g.visib_fract if np.isfinite(g.visib_fract) else 1.0
            if vf < min_visib:
                continue
            p = extract_patch(f.depth, rgb, K.fx, K.fy, K.cx, K.cy, g.mask_visib, g.T_cam_obj,
                              obj_index_by_id[g.obj_id], vf, cfg, group=int(getattr(s, "scene_id", 0)))
            if p is not None:
                out.append(p)
    return out


def save_patches(path: str | Path, patches: list[InstancePatch]) -> Path:
    """All patches in one compressed .npz (arrays stacked; rgb omitted when absent)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not patches:
        raise DatasetError("no patches to save")
    arrs: dict[str, np.ndarray] = {
        "depth": np.stack([p.depth for p in patches]), "mask": np.stack([p.mask for p in patches]),
        "K": np.stack([p.K for p in patches]), "box": np.stack([p.box for p in patches]),
        "T_cam_obj": np.stack([p.T_cam_obj for p in patches]),
        "obj_index": np.array([p.obj_index for p in patches]), "visib_fract": np.array([p.visib_fract for p in patches]),
        "group": np.array([p.group for p in patches])}
    if all(p.rgb is not None for p in patches):
        arrs["rgb"] = np.stack([p.rgb for p in patches])
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez_compressed(tmp, **arrs)
    tmp.replace(path)
    return path


def load_patches(path: str | Path) -> list[InstancePatch]:
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"patch cache {path} does not exist")
    with np.load(path, allow_pickle=False) as z:
        a = {k: z[k] for k in z.files}   # each z[k] decompresses the whole array: read once
    rgb = a.get("rgb")
    return [InstancePatch(a["depth"][i], None if rgb is None else rgb[i], a["mask"][i], a["K"][i], a["box"][i],
                          a["T_cam_obj"][i], int(a["obj_index"][i]), float(a["visib_fract"][i]), int(a["group"][i]))
            for i in range(len(a["obj_index"]))]


def usable_patches(patches: list[InstancePatch], cfg: CropConfig) -> tuple[list[InstancePatch], int]:
    """(patches whose un-augmented crop has enough points for the network, number dropped):
    the frame-level pixel check of :func:`extract_patch` can pass while the resampled patch,
    cut to the crop box and the depth window, keeps fewer (thin parts seen edge-on)."""
    keep = []
    for p in patches:
        depth = p.depth.astype(np.float32) * np.float32(DEPTH_UNIT_M)
        crop = build_crop(depth, *p.K, p.mask, p.box, cfg, "rgbd" if p.rgb is not None else "depth", rgb=p.rgb,
                          rng=None)
        if not isinstance(crop, str):
            keep.append(p)
    return keep, len(patches) - len(keep)


def split_by_group(patches: list[InstancePatch], val_frac: float) -> tuple[list[InstancePatch], list[InstancePatch]]:
    """(train, val): the last ``val_frac`` of the scene groups (at least one when > 1 group) go to val."""
    groups = sorted({p.group for p in patches})
    n_val = int(round(val_frac * len(groups)))
    if val_frac > 0 and len(groups) > 1:
        n_val = max(1, min(n_val, len(groups) - 1))
    val_groups = set(groups[len(groups) - n_val:]) if n_val else set()
    return ([p for p in patches if p.group not in val_groups], [p for p in patches if p.group in val_groups])


# ---------------------------------------------------------------------------------- augmentation

def augment_depth(depth: np.ndarray, aug: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """Extra axial noise (sigma ~ U(0, depth_sigma_m) * (1 + z^2)), pixel dropouts and holes."""
    d = depth.copy()
    valid = d > 0
    if aug.depth_sigma_m > 0:
        sig = rng.uniform(0, aug.depth_sigma_m)
        d[valid] += (rng.standard_normal(int(valid.sum())) * sig * (1.0 + d[valid] ** 2)).astype(np.float32)
    if aug.p_pixel_drop > 0:
        d[rng.random(d.shape) < rng.uniform(0, aug.p_pixel_drop)] = 0
    if aug.max_holes > 0:
        H, W = d.shape
        for _ in range(int(rng.integers(0, aug.max_holes + 1))):
            c = (int(rng.integers(0, W)), int(rng.integers(0, H)))
            ax = tuple(int(round(rng.uniform(*aug.hole_radius))) for _ in range(2))
            hole = np.zeros(d.shape, np.uint8)
            cv2.ellipse(hole, c, ax, float(rng.uniform(0, 180)), 0, 360, 1, -1)
            d[hole > 0] = 0
    d[d < 0] = 0
    return d


def augment_mask(mask: np.ndarray, aug: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """Erode or dilate by 1..mask_px px with probability p_mask (segmentation errors)."""
    if aug.p_mask <= 0 or rng.random() >= aug.p_mask:
        return mask
    k = np.ones((3, 3), np.uint8)
    it = int(rng.integers(1, aug.mask_px + 1))
    m = mask.astype(np.uint8)
    m = cv2.erode(m, k, iterations=it) if rng.random() < 0.5 else cv2.dilate(m, k, iterations=it)
    return m > 0 if m.any() else mask


def augment_rgb(rgb: np.ndarray, aug: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """Brightness, contrast and per-channel gain jitter + Gaussian noise (uint8 in/out)."""
    x = rgb.astype(np.float32)
    if aug.contrast > 0:
        mu = x.mean()
        x = (x - mu) * (1 + rng.uniform(-aug.contrast, aug.contrast)) + mu
    if aug.brightness > 0:
        x = x * (1 + rng.uniform(-aug.brightness, aug.brightness)) * (1 + rng.uniform(-0.08, 0.08, 3))
    if aug.rgb_noise > 0:
        x = x + rng.standard_normal(x.shape).astype(np.float32) * rng.uniform(0, aug.rgb_noise)
    return np.clip(x, 0, 255).astype(np.uint8)


class CropDataset(torch.utils.data.Dataset):
    """Crops of patches for training (``augment`` given) or validation (deterministic).

    Item: dict of tensors img (C, S, S), points (N, 3), choose (N,), obj_idx (), centroid (3,)
    float64, K_crop (4,) float64 crop intrinsics fx, fy, cx, cy (px), R_gt (3, 3), t_gt (3,)
    (object origin in the centred camera frame), T_cam_obj (4, 4) float64, index ().
    ``dense_targets`` (GFA-Net's dense head): also depth_map (S, S) float32 m and mask_map
    (S, S) bool, the un-augmented patch depth and GT visible mask cut with the crop's own
    (jittered) box, nearest-neighbour, so crop pixel (u, v) back-projects with K_crop.
    """

    def __init__(self, patches: list[InstancePatch], cfg: CropConfig, modality: str,
                 augment: AugmentConfig | None = None, seed: int = 0, dense_targets: bool = False) -> None:
        if not patches:
            raise DatasetError("no training instances: the data has no GT instance of the chosen objects with "
                               "enough visible depth")
        self.patches, self.cfg, self.modality = patches, cfg, modality
        self.augment, self.seed, self.epoch = augment, int(seed), 0
        self.dense_targets = bool(dense_targets)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.patches)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        p = self.patches[i]
        depth = p.depth.astype(np.float32) * np.float32(DEPTH_UNIT_M)
        crop, box = None, p.box
        if self.augment is not None:
            rng = np.random.default_rng([self.seed, self.epoch, int(i)])
            a = self.augment
            d = augment_depth(depth, a, rng)
            m = augment_mask(p.mask, a, rng)
            rgb = None if p.rgb is None else augment_rgb(p.rgb, a, rng)
            box = jitter_box(p.box, rng, a.shift, a.scale)
            crop = build_crop(d, *p.K, m, box, self.cfg, self.modality, rgb=rgb, rng=rng)
        if crop is None or isinstance(crop, str):  # no augmentation, or it removed too many points
            box = p.box
            crop = build_crop(depth, *p.K, p.mask, p.box, self.cfg, self.modality, rgb=p.rgb, rng=None)
        if isinstance(crop, str):
            raise DatasetError(f"patch {i}: {crop}")
        T = p.T_cam_obj
        extra = {}
        if self.dense_targets:
            S = self.cfg.crop_size
            extra = {"depth_map": torch.from_numpy(warp(depth, box, S, nearest=True)),
                     "mask_map": torch.from_numpy(warp(p.mask.astype(np.uint8), box, S, nearest=True) > 0)}
        return extra | {"img": torch.from_numpy(crop.img), "points": torch.from_numpy(crop.points),
                "choose": torch.from_numpy(crop.choose), "obj_idx": torch.tensor(p.obj_index, dtype=torch.long),
                "centroid": torch.from_numpy(crop.centroid), "K_crop": torch.from_numpy(crop.K_crop),
                "R_gt": torch.from_numpy(T[:3, :3].astype(np.float32)),
                "t_gt": torch.from_numpy((T[:3, 3] - crop.centroid).astype(np.float32)),
                "T_cam_obj": torch.from_numpy(T), "index": torch.tensor(i)}

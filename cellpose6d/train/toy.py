"""A tiny toy data set for tests and smoke runs: two small asymmetric parts floating in
front of a background plane, rendered with the ray-cast renderer at 320 x 240.

Not a substitute for the bin-picking generator (no physics, no bin, no sensor model
beyond Gaussian noise and dropouts); it exists so that learning can be shown in seconds.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import trimesh

from ..data.bop import BopSample, GTInstance
from ..geometry.rotations import random_rotations
from ..objects.library import build_model
from ..objects.model import ObjectLibrary
from ..render.raycast import Renderer
from ..types import CameraIntrinsics, Frame

TOY_K = CameraIntrinsics(fx=300.0, fy=300.0, cx=160.0, cy=120.0, width=320, height=240)


def toy_library() -> ObjectLibrary:
    """Two asymmetric parts (~6 cm): an L-bracket and a skewed wedge (convex hull)."""
    a = trimesh.creation.box((0.06, 0.02, 0.02))
    b = trimesh.creation.box((0.02, 0.04, 0.02))
    b.apply_translation((0.02, 0.03, 0.0))
    bracket = trimesh.util.concatenate([a, b])
    bracket.apply_translation(-bracket.bounds.mean(0))
    hull = trimesh.convex.convex_hull(np.array([
        [-0.03, -0.015, -0.01], [0.03, -0.015, -0.01], [-0.03, 0.02, -0.01], [0.02, 0.015, -0.01],
        [-0.03, -0.015, 0.02], [0.0, -0.015, 0.015], [-0.03, 0.005, 0.025]]))
    hull.apply_translation(-hull.bounds.mean(0))
    return ObjectLibrary([
        build_model("toy_bracket", 1, bracket, check_watertight=False, color=(200, 80, 60), n_points=1000),
        build_model("toy_wedge", 2, hull, check_watertight=False, color=(60, 120, 200), n_points=1000),
    ], source="toy")


def toy_samples(library: ObjectLibrary, n_frames: int, seed: int = 0, K: CameraIntrinsics = TOY_K,
                max_objects: int = 2, depth_noise_m: float = 0.001) -> list[BopSample]:
    """``n_frames`` rendered frames (depth with Gaussian noise, shaded RGB, GT masks/poses).
    Frame ``i`` draws from ``default_rng([seed, i])``; scene_id = i."""
    models = list(library)
    plane = trimesh.creation.box((2.0, 2.0, 0.01))
    out = []
    for i in range(int(n_frames)):
        rng = np.random.default_rng([int(seed), i])
        k = int(rng.integers(1, max_objects + 1))
        chosen = [models[j] for j in rng.choice(len(models), size=k, replace=k > len(models))]
        poses = []
        Rs = random_rotations(k, rng)
        for j in range(k):
            z = rng.uniform(0.45, 0.65)
            T = np.eye(4)
            T[:3, :3] = Rs[j]
            T[:3, 3] = (rng.uniform(-0.25, 0.25) * z, rng.uniform(-0.2, 0.2) * z, z)
            poses.append(T)
        bg = plane.copy()
        bg.apply_translation((0, 0, rng.uniform(0.75, 0.9)))
        r = Renderer([m.mesh for m in chosen])
        ren = r.render(poses, K, extra_static=[bg])
        depth = ren.depth.copy()
        hit = depth > 0
        depth[hit] += rng.normal(0, depth_noise_m, int(hit.sum())).astype(np.float32)
        depth[rng.random(depth.shape) < 0.01] = 0
        light = rng.normal(size=3)
        light[2] = -abs(light[2]) - 1.0
        light /= np.linalg.norm(light)
        shade = 0.35 + 0.65 * np.abs(ren.normals @ light)
        rgb = np.full(depth.shape + (3,), 90.0, np.float32)
        for j, m in enumerate(chosen):
            rgb[ren.ids == j] = np.asarray(m.color, np.float32)
        rgb *= shade[..., None]
        rgb += rng.normal(0, 3.0, rgb.shape)
        frame = Frame(depth=depth.astype(np.float32), intrinsics=K, rgb=np.clip(rgb, 0, 255).astype(np.uint8))
        gts = []
        for j, (m, T) in enumerate(zip(chosen, poses)):
            mask = ren.ids == j
            alone, _ = r.render_alone(j, T, K)
            n_all = int(alone.sum())
            gts.append(GTInstance(m.obj_id, T, mask, float(mask.sum()) / n_all if n_all else 0.0, j))
        out.append(BopSample(i, 0, frame, gts))
    return out


def tiny_pixelfusion_kwargs() -> dict:
    """Very narrow PixelFusionNet sizes (~80 k parameters) for tests and smoke runs."""
    from ..estimate.pixelfusion import PixelFusionNet

    return PixelFusionNet.tiny_kwargs()


def tiny_refiner_kwargs() -> dict:
    """Very narrow PoseRefineNet sizes for tests and smoke runs."""
    return dict(point_widths=(16, 32), emb_widths=(32,), fuse_widths=(64, 64), head_widths=(64, 32))


def tiny_net_kwargs(estimator: str) -> dict:
    """Tiny sizes for a registered learned estimator: its network's ``tiny_kwargs()`` (the
    network's defaults when it has none)."""
    from ..estimate.crops import estimator_class

    cls, _ = estimator_class(estimator)
    f = getattr(cls.network_cls, "tiny_kwargs", None)
    return dict(f()) if callable(f) else {}


@dataclass
class ToySet:
    """Toy training data of the learning tests: the toy library, its rendered frames, the
    train (augmented) / validation (deterministic) crop datasets and the ObjectTensors."""

    library: ObjectLibrary
    samples: list
    train_ds: Any
    val_ds: Any
    objs: Any
    n_val: int


def toy_datasets(crop, modality: str, n_frames: int = 48, seed: int = 0, val_frac: float = 0.25) -> ToySet:
    """``n_frames`` toy frames (seed ``seed``) cut into instance crops (``crop``: a CropConfig)
    of ``modality`` ("rgbd" / "depth"), split by frame into train / validation."""
    from .data import AugmentConfig, CropDataset, patches_from_samples, split_by_group
    from .loop import ObjectTensors

    lib = toy_library()
    samples = toy_samples(lib, n_frames, seed=seed)
    patches = patches_from_samples(samples, {m.obj_id: i for i, m in enumerate(lib)}, crop)
    tr, va = split_by_group(patches, val_frac)
    return ToySet(lib, samples, CropDataset(tr, crop, modality, AugmentConfig(), seed=seed),
                  CropDataset(va, crop, modality, None), ObjectTensors.from_models(list(lib)), len(va))


def crop_net_meta(network_cls: type, architecture: str, modality: str, library: ObjectLibrary,
                  net_kwargs: dict, crop) -> dict:
    """The checkpoint meta a crop estimator needs to load a network trained outside
    ``run_training`` (tests, notebooks)."""
    from ..weights import FORMAT_ESTIMATOR

    return {"format": FORMAT_ESTIMATOR, "architecture": architecture, "network_class": network_cls.__name__,
            "modality": modality, "objects": library.names, "diameters": [m.diameter for m in library],
            "net_kwargs": net_kwargs, "crop": asdict(crop)}

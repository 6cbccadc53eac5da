"""Synthetic bin-picking frames: physics drop -> camera views -> ray cast -> noise/shading -> BOP.

Each *scene* is one pybullet drop of 1..N parts into the cell's bin (``layout: pile``), or
1..N parts standing apart in stable poses on the bin floor or table top (``layout: upright``,
:mod:`cellpose6d.data.synth.upright`); ``views_per_scene`` cameras then look at the same
layout (amortises physics; one BOP scene folder per layout, world = robot base, so every
image has ``cam_R_w2c``/``cam_t_w2c``).

Determinism: scene ``s`` draws everything from ``np.random.SeedSequence([seed, s])``, so a
scene does not depend on how many frames are requested, and the same seed gives
byte-identical files.
"""
from __future__ import annotations

import json
import math
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Iterator

import numpy as np
from tqdm import tqdm

from ...cell import Cell, default_cell
from ...errors import ConfigError, InputError
from ...objects.model import ObjectLibrary, ObjectModel
from ...render.raycast import Renderer
from ...types import Frame
from ..bop import BopSample, BopSceneWriter, GTInstance
from .config import SynthConfig
from .distractors import (DistractorSceneWriter, distractor_materials, distractor_rng, drop_slots,
                          sample_distractors)
from .look import PileLook, look_rng, sample_pile_look, shade_look, view_noise, view_sensor
from .noise import apply_depth_noise, apply_sensor
from .physics import PhysicsDropper
from .scene import sample_camera, sample_intrinsics, static_meshes
from .shading import random_light_dir, shade_rgb
from .upright import UprightPlacer


def _invert(T: np.ndarray) -> np.ndarray:
    Ti = np.eye(4)
    Ti[:3, :3] = T[:3, :3].T
    Ti[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return Ti


def _bbox_xywh(box: tuple[int, int, int, int], mask: np.ndarray) -> list[int]:
    """BOP [x, y, w, h] of a mask given in a (u0, v0, u1, v1) window; [-1, -1, 0, 0] if empty."""
    vs, us = np.nonzero(mask)
    if us.size == 0:
        return [-1, -1, 0, 0]
    return [int(box[0] + us.min()), int(box[1] + vs.min()), int(us.max() - us.min() + 1), int(vs.max() - vs.min() + 1)]


def _penetration_pairs(dropper: PhysicsDropper, models: list[ObjectModel], poses: list[np.ndarray],
                       keep: list[int]) -> list[int]:
    """Greedy subset of ``keep`` (drop order) with no pair penetrating beyond the tolerance."""
    tol = dropper.cfg.max_penetration_m
    out: list[int] = []
    for i in keep:
        ms = [models[j] for j in out] + [models[i]]
        ps = [poses[j] for j in out] + [poses[i]]
        if dropper.max_penetration(ms, ps) <= tol:
            out.append(i)
    return out


class SceneSampler:
    """Samples layouts (object choice + physics drop, or upright placement) for a library in a cell."""

    def __init__(self, library: ObjectLibrary, cell: Cell, config: SynthConfig) -> None:
        if len(library) == 0:
            raise InputError("object library is empty; expected at least one part to drop")
        self.models = list(library)
        self.cell, self.cfg = cell, config
        self.dropper = self.placer = None
        if config.layout == "upright":
            self.placer = UprightPlacer(library, cell, config.upright)
        else:
            self.dropper = PhysicsDropper(cell, config.physics)

    def close(self) -> None:
        if self.dropper is not None:
            self.dropper.close()

    def sample_upright(self, parts: list[ObjectModel], rng: np.random.Generator,
                       distractors: list[ObjectModel], drng: np.random.Generator | None):
        """The ``upright`` layout: the parts placed first (drawing from ``rng``), then the
        distractors in the space left (from ``drng``, their stable poses computed per layout),
        so the parts do not depend on the distractors."""
        idx, poses, taken = self.placer.place(parts, rng)
        out: tuple = ([parts[i] for i in idx], poses, [], [])
        if distractors:
            didx, dposes, _ = self.placer.place(distractors, drng, occupied=taken, cached=False)
            out = (out[0], out[1], [distractors[i] for i in didx], dposes)
        return out

    def sample(self, rng: np.random.Generator, distractors: list[ObjectModel] | None = None,
               drng: np.random.Generator | None = None) -> tuple[list[ObjectModel], list[np.ndarray],
                                                                 list[ObjectModel], list[np.ndarray]]:
        """(models, T_base_obj, distractors, T_base_distractor) of one settled pile; bodies that
        left the bin are removed, and piles whose true meshes interpenetrate are re-dropped (then
        thinned greedily). ``distractors`` are dropped with the parts at random positions of the
        drop order (:func:`drop_slots`, drawn from ``drng``)."""
        c = self.cfg
        n = int(rng.integers(c.min_parts, c.max_parts + 1))
        if c.same_class_p > 0 and rng.random() < c.same_class_p:  # no draw at 0: older seeds keep their piles
            parts = [self.models[int(rng.integers(0, len(self.models)))]] * n
        else:
            parts = [self.models[int(i)] for i in rng.integers(0, len(self.models), n)]
        extra = list(distractors or [])
        if self.placer is not None:
            return self.sample_upright(parts, rng, extra, drng)
        is_part = np.ones(n + len(extra), bool)
        if extra:
            is_part[drop_slots(n, len(extra), drng)] = False
        models: list[ObjectModel] = []
        it_p, it_d = iter(parts), iter(extra)
        for p in is_part:
            models.append(next(it_p) if p else next(it_d))

        def split(idx: list[int], poses: list[np.ndarray]):
            return ([models[i] for i in idx if is_part[i]], [poses[i] for i in idx if is_part[i]],
                    [models[i] for i in idx if not is_part[i]], [poses[i] for i in idx if not is_part[i]])

        best: tuple = ([], [], [], [])
        for _ in range(c.physics.retries + 1):
            poses = self.dropper.drop(models, rng)
            keep = [i for i, (m, T) in enumerate(zip(models, poses)) if self.dropper.inside_bin(m, T)]
            if not is_part[keep].any():
                continue
            ms, ps = [models[i] for i in keep], [poses[i] for i in keep]
            if self.dropper.max_penetration(ms, ps) <= c.physics.max_penetration_m:
                return split(keep, poses)
            ok = _penetration_pairs(self.dropper, models, poses, keep)
            if is_part[ok].sum() > len(best[0]):
                best = split(ok, poses)
        return best


def iter_synth_frames(library: ObjectLibrary, n_frames: int | None, seed: int = 0, config: SynthConfig | None = None,
                      cell: Cell | None = None, progress: bool = False) -> Iterator[BopSample]:
    """Yield ``n_frames`` synthetic :class:`BopSample` frames (in memory, nothing on disk);
    ``n_frames=None`` streams forever (on-the-fly training data).

    ``frame.depth`` is the noisy sensor depth exactly as the dataset writer stores it
    (0.1 mm uint16 by default); ``extras`` has ``depth_clean`` (noise-free z, float32 m),
    ``depth_raw`` (uint16), ``depth_scale_mm``, ``px_count_all`` and ``bbox_obj`` per GT,
    ``obj_names`` and ``sensor`` (the view's depth-sensor model), and the pile's distractors
    (:class:`DistractorConfig`; not GT instances): ``distractors`` (their ObjectModels, meshes
    in their own frames), ``distractor_poses`` (T_cam_obj per distractor) and
    ``distractor_labels`` ((H, W) int16: j where distractor j is the visible surface, -1
    elsewhere). GT instances are in drop order; ``obj_id`` = ObjectModel.obj_id.
    """
    cfg = (config or SynthConfig()).validate()
    if n_frames is not None and (not isinstance(n_frames, (int, np.integer)) or n_frames < 0):
        raise InputError(f"n_frames must be a non-negative integer or None (endless), got {n_frames!r}")
    total = math.inf if n_frames is None else int(n_frames)
    cell = cell or default_cell()
    statics, static_names = static_meshes(cell)
    static_ids = {name: -2 - j for j, name in enumerate(static_names)}
    sampler = SceneSampler(library, cell, cfg)
    bar = tqdm(total=n_frames, desc="synth", unit="frame", disable=not progress)
    try:
        produced, scene = 0, 0
        while produced < total:
            rng = np.random.default_rng(np.random.SeedSequence([int(seed), scene]))
            drng = distractor_rng(seed, scene)
            extra = sample_distractors(cfg.distractors, cfg.look, drng)
            models, poses, dis, dis_poses = sampler.sample(rng, extra, drng)
            renderer = Renderer([m.mesh for m in models + dis], nthreads=0)
            n_views = int(min(cfg.views_per_scene, total - produced))
            palette_base = _palette(models, static_ids, cfg, rng)
            light_base = random_light_dir(cfg.rgb.light_cone_deg, rng)
            lrng = pile_look = None
            if cfg.look.enabled:
                lrng = look_rng(seed, scene)
                pile_look = sample_pile_look([m.color for m in models], list(static_ids.values()), cfg.look, lrng)
            _add_distractor_looks(len(models), dis, palette_base, pile_look, cfg, drng)
            for im in range(n_views):
                yield _render_view(scene, im, models, poses, renderer, statics, palette_base, light_base, cell, cfg, rng,
                                   pile_look, lrng, dis, dis_poses)
                produced += 1
                bar.update(1)
            scene += 1
    finally:
        bar.close()
        sampler.close()


def _palette(models: list[ObjectModel], static_ids: dict[str, int], cfg: SynthConfig,
             rng: np.random.Generator) -> dict[int, np.ndarray]:
    pal: dict[int, np.ndarray] = {}
    for k, m in enumerate(models):
        base = np.asarray(m.color, np.float64).reshape(3)
        pal[k] = np.clip(base * (1.0 + rng.uniform(-cfg.rgb.color_jitter, cfg.rgb.color_jitter, 3)), 0, 255)
    if "bin" in static_ids:
        pal[static_ids["bin"]] = np.asarray(cfg.rgb.bin_color, float) * (1 + rng.uniform(-0.1, 0.1))
    if "table" in static_ids:
        pal[static_ids["table"]] = np.asarray(cfg.rgb.table_color, float) * (1 + rng.uniform(-0.1, 0.1))
    return pal


def _add_distractor_looks(n_parts: int, distractors: list[ObjectModel], palette: dict[int, np.ndarray],
                          pile_look: PileLook | None, cfg: SynthConfig, rng: np.random.Generator) -> None:
    """Colour (their ``ObjectModel.color``) and, with the look, material of the distractors,
    renderer ids ``n_parts + j``, added to ``palette`` and ``pile_look`` in place."""
    for j, (d, (spec, shin)) in enumerate(zip(distractors, distractor_materials(len(distractors), cfg.look, rng))):
        k = n_parts + j
        palette[k] = np.asarray(d.color, np.float64)
        if pile_look is not None:
            pile_look.albedo[k], pile_look.specular[k], pile_look.shininess[k] = palette[k], spec, shin


def _albedo_map(ids: np.ndarray, colors: dict[int, np.ndarray]) -> np.ndarray:
    """(H, W) float32 grey albedo in [0, 1] (mean of the 0..255 surface colour) per renderer id."""
    lo = min(min(colors), int(ids.min(initial=-1)))
    hi = max(max(colors), int(ids.max(initial=-1)))
    lut = np.zeros(hi - lo + 1, np.float32)
    for k, c in colors.items():
        lut[k - lo] = float(np.mean(c)) / 255.0
    return np.take(lut, ids - lo)


def _render_view(scene: int, im: int, models: list[ObjectModel], poses: list[np.ndarray], renderer: Renderer,
                 statics: list, palette: dict[int, np.ndarray], light_base: np.ndarray, cell: Cell,
                 cfg: SynthConfig, rng: np.random.Generator, pile_look: PileLook | None = None,
                 lrng: np.random.Generator | None = None, distractors: list[ObjectModel] | None = None,
                 distractor_poses: list[np.ndarray] | None = None) -> BopSample:
    distractors, distractor_poses = distractors or [], distractor_poses or []
    K = sample_intrinsics(cfg.camera, rng)
    T_base_cam = sample_camera(cell, cfg.camera, rng)
    T_cam_base = _invert(T_base_cam)
    out = renderer.render(poses + distractor_poses, K, extra_static=statics, T_cam_world=T_cam_base)
    ids = out.ids
    clean = out.depth
    noise = cfg.noise if pile_look is None else view_noise(cfg.noise, cfg.look, lrng)
    sensor, srng = "basic", None
    if cfg.sensor == "basic":
        noisy = apply_depth_noise(clean, out.normals, K, noise, rng)
    else:  # its own stream, drawn where the basic model draws, so the other draws stay in order
        srng = np.random.default_rng(int(rng.integers(2 ** 63)))
    rgb = None
    if cfg.rgb_enabled and pile_look is not None:
        rgb = shade_look(ids, out.normals, K, pile_look, cfg.look, T_cam_base[:3, :3], lrng)
    elif cfg.rgb_enabled:
        light_cam = T_cam_base[:3, :3] @ light_base
        rgb = shade_rgb(ids, out.normals, palette, light_cam, cfg.rgb, rng)
    if srng is not None:
        sensor, params = view_sensor(cfg, srng)
        colors = pile_look.albedo if pile_look is not None else {-1: np.asarray(cfg.rgb.background_color, float), **palette}
        albedo = _albedo_map(ids, colors)
        grey = rgb.mean(axis=2, dtype=np.float32) if rgb is not None else albedo * np.float32(255.0)
        noisy = apply_sensor(sensor, clean, out.normals, K, albedo, grey, noise, params, srng)
    scale = cfg.depth_scale_mm
    units = np.round(noisy * (1000.0 / scale))
    units[(units < 0) | (units > 65535)] = 0
    depth_raw = units.astype(np.uint16)
    frame = Frame.from_raw(depth_raw, K, depth_scale_m=scale / 1000.0, rgb=rgb, T_base_cam=T_base_cam,
                           frame_id=f"{scene:06d}/{im:06d}")
    gt, n_all, bboxes = [], [], []
    for k, (m, T) in enumerate(zip(models, poses)):
        mask = ids == k
        alone, box = renderer.render_alone(k, T, K, T_cam_world=T_cam_base)
        na = int(alone.sum())
        nv = int(mask.sum())
        gt.append(GTInstance(int(m.obj_id), T_cam_base @ T, mask, float(nv / na) if na > 0 else 0.0, k))
        n_all.append(na)
        bboxes.append(_bbox_xywh(box, alone))
    n = len(models)
    labels = np.where(ids >= n, ids - n, -1).astype(np.int16)
    extras = {"depth_clean": clean, "depth_raw": depth_raw, "depth_scale_mm": scale, "px_count_all": n_all,
              "bbox_obj": bboxes, "obj_names": [m.name for m in models], "sensor": sensor,
              "distractors": distractors, "distractor_poses": [T_cam_base @ T for T in distractor_poses],
              "distractor_labels": labels}
    return BopSample(scene, im, frame, gt, extras)


def generate_dataset(library: ObjectLibrary, out_dir: str | Path, n_frames: int, seed: int = 0,
                     config: SynthConfig | None = None, cell: Cell | None = None, progress: bool = True,
                     write_models: bool = True) -> Path:
    """Write ``n_frames`` frames as a BOP dataset under ``out_dir``; returns ``out_dir``.

    Layout: ``out_dir/<config.split>/NNNNNN/{scene_camera,scene_gt,scene_gt_info}.json,
    rgb/, depth/, mask_visib/`` (one scene folder per pile), ``out_dir/models/`` (the
    library as BOP models, when ``write_models``), ``out_dir/synth_config.json``
    (seed + config + object names, for provenance); with distractors on, each scene folder
    also holds ``scene_distractors.json`` and ``mask_distractors/``
    (:class:`DistractorSceneWriter`). Refuses a non-empty split folder.
    """
    cfg = (config or SynthConfig()).validate()
    out = Path(out_dir)
    split = out / cfg.split
    if split.exists() and any(split.iterdir()):
        raise ConfigError(f"{split} already contains files; choose an empty output directory")
    split.mkdir(parents=True, exist_ok=True)
    # Image encoding (cv2 releases the GIL) runs on one writer thread, overlapping with the
    # next frame's rendering. A single FIFO worker keeps the JSON order, so output is
    # identical to serial writing; at most 2 frames wait in the queue (bounded memory).
    pending: deque[Future] = deque()
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="bop-writer") as pool:
        writer: BopSceneWriter | None = None
        dwriter: DistractorSceneWriter | None = None
        current = -1
        for s in iter_synth_frames(library, n_frames, seed, cfg, cell, progress=progress):
            if s.scene_id != current:
                for w in (writer, dwriter):
                    if w is not None:
                        pending.append(pool.submit(w.close))
                writer = BopSceneWriter(split / f"{s.scene_id:06d}", depth_scale_mm=cfg.depth_scale_mm,
                                        png_compression=cfg.png_compression, rgb_ext=cfg.rgb_ext)
                if cfg.distractors.count[1] > 0:
                    dwriter = DistractorSceneWriter(split / f"{s.scene_id:06d}")
                current = s.scene_id
            pending.append(pool.submit(writer.add, s.im_id, s.frame, s.gt, px_count_all=s.extras["px_count_all"],
                                       bbox_obj=s.extras["bbox_obj"], depth_raw=s.extras["depth_raw"]))
            if dwriter is not None:
                pending.append(pool.submit(dwriter.add, s.im_id, s.extras["distractors"], s.extras["distractor_poses"],
                                           s.extras["distractor_labels"]))
            while len(pending) > 2:
                pending.popleft().result()  # re-raises a writer error here
        for w in (writer, dwriter):
            if w is not None:
                pending.append(pool.submit(w.close))
        while pending:
            pending.popleft().result()
    if write_models:
        from ...objects.library import export_bop
        export_bop(library, out / "models")
    c = cfg.camera
    fx = 0.5 * (c.fx_range[0] + c.fx_range[1]) * c.width / 640.0
    # Dataset-level camera.json (BOP): nominal values; each image's own K is in scene_camera.json.
    (out / "camera.json").write_text(json.dumps({"cx": (c.width - 1) / 2.0, "cy": (c.height - 1) / 2.0,
                                                 "depth_scale": cfg.depth_scale_mm, "fx": fx, "fy": fx,
                                                 "height": c.height, "width": c.width}, indent=2) + "\n")
    meta = {"seed": int(seed), "n_frames": int(n_frames), "n_scenes": int(math.ceil(n_frames / cfg.views_per_scene)),
            "objects": [[m.name, int(m.obj_id)] for m in library], "config": cfg.to_dict()}
    (out / "synth_config.json").write_text(json.dumps(meta, indent=2) + "\n")
    return out

"""Distractors: generated objects that are not in the library (packaging, foreign parts, tools).

They are dropped into the bin with the parts by the same physics, rendered in depth and colour
and occlude the parts, but they are not ground-truth instances. Shapes (:data:`DISTRACTOR_KINDS`)
are convex, so the physics' convex hull is exact: ``box`` (extents L x (0.3..1) L x (0.3..1) L),
``plate`` (L x (0.4..1) L x 2..8 mm), ``cylinder`` and ``capsule`` (length L, diameter
(0.15..0.6) L), ``sphere`` (diameter L) and ``hull`` (the convex hull of 8..20 random points in
a box of L x (0.3..1) L x (0.3..1) L), with L, the largest extent, uniform in
:attr:`DistractorConfig.size_m`. Colours and materials come from the look's ranges
(:class:`LookConfig`), in the default look too.

Every draw comes from the distractors' own stream (``distractor_rng``), so a configuration
without distractors draws nothing from it and its frames depend on the other streams alone. A written dataset
records them beside the BOP files (:class:`DistractorSceneWriter`, :func:`read_distractors`).
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import trimesh

from ...errors import ConfigError, DatasetError
from ...objects.model import ObjectModel
from ..bop import pose_from_bop, pose_to_bop
from .config import DISTRACTOR_KINDS, DistractorConfig, LookConfig
from .look import random_color

DISTRACTOR_OBJ_ID = 0  # BOP object ids start at 1: 0 is no library part
_SURFACE_SAMPLES = 400  # surface points of the physics' interpenetration check


def distractor_rng(seed: int, scene: int) -> np.random.Generator:
    """The distractors' own random stream of scene ``scene``."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(scene), 0xD157]))


def _ratio(rng: np.random.Generator, lo: float, hi: float = 1.0) -> float:
    return float(rng.uniform(lo, hi))


def distractor_mesh(kind: str, size_m: float, rng: np.random.Generator) -> trimesh.Trimesh:
    """Watertight convex mesh of ``kind`` whose largest extent is about ``size_m`` (m), centred on
    its bounding box (the drop draws its orientation)."""
    L = float(size_m)
    if kind == "box":
        m = trimesh.creation.box(extents=[L, L * _ratio(rng, 0.3), L * _ratio(rng, 0.3)])
    elif kind == "plate":
        m = trimesh.creation.box(extents=[L, L * _ratio(rng, 0.4), _ratio(rng, 0.002, 0.008)])
    elif kind == "cylinder":
        m = trimesh.creation.cylinder(radius=0.5 * L * _ratio(rng, 0.15, 0.6), height=L, sections=24)
    elif kind == "capsule":
        r = 0.5 * L * _ratio(rng, 0.15, 0.6)
        m = trimesh.creation.capsule(height=max(L - 2 * r, 1e-3), radius=r, count=[12, 12])
    elif kind == "sphere":
        m = trimesh.creation.icosphere(subdivisions=2, radius=0.5 * L)
    elif kind == "hull":
        ext = np.array([L, L * _ratio(rng, 0.3), L * _ratio(rng, 0.3)])
        pts = rng.uniform(-0.5, 0.5, (int(rng.integers(8, 21)), 3)) * ext
        m = trimesh.convex.convex_hull(pts)
    else:
        raise ConfigError(f"unknown distractor kind {kind!r}; expected one of {', '.join(DISTRACTOR_KINDS)}")
    m.apply_translation(-m.bounds.mean(axis=0))
    return m


def _surface_points(mesh: trimesh.Trimesh, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) area-weighted random surface points and their (n, 3) face normals."""
    area = np.asarray(mesh.area_faces, float)
    f = rng.choice(len(area), n, p=area / area.sum())
    a, b = rng.random(n), rng.random(n)
    flip = a + b > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    tri = np.asarray(mesh.triangles, float)[f]
    p = tri[:, 0] + a[:, None] * (tri[:, 1] - tri[:, 0]) + b[:, None] * (tri[:, 2] - tri[:, 0])
    return p, np.asarray(mesh.face_normals, float)[f]


def sample_distractors(cfg: DistractorConfig, look: LookConfig, rng: np.random.Generator) -> list[ObjectModel]:
    """The distractors of one pile: a count uniform in ``cfg.count``, each of a kind uniform in
    ``cfg.kinds`` with its largest extent uniform in ``cfg.size_m`` and a random colour
    (``ObjectModel.color``) from the look's ranges. obj_id ``DISTRACTOR_OBJ_ID``; names
    ``distractor_<j>_<kind>``."""
    lo, hi = cfg.count
    if hi == 0:
        return []
    out = []
    for j in range(int(rng.integers(lo, hi + 1))):
        kind = cfg.kinds[int(rng.integers(len(cfg.kinds)))]
        mesh = distractor_mesh(kind, rng.uniform(*cfg.size_m), rng)
        pts, nrm = _surface_points(mesh, _SURFACE_SAMPLES, rng)
        v = np.asarray(mesh.convex_hull.vertices, float)
        diam = float(np.sqrt(((v[:, None] - v[None]) ** 2).sum(-1).max()))
        color = np.clip(np.rint(random_color(look, rng)), 0, 255).astype(np.uint8)
        out.append(ObjectModel(f"distractor_{j}_{kind}", DISTRACTOR_OBJ_ID, mesh, diam, points=pts, normals=nrm,
                               color=color))
    return out


def distractor_materials(n: int, look: LookConfig, rng: np.random.Generator) -> list[tuple[float, float]]:
    """(specular strength, shininess) of ``n`` distractors, from the look's ranges."""
    return [(float(rng.uniform(*look.specular)), float(rng.uniform(*look.shininess))) for _ in range(n)]


def drop_slots(n_parts: int, n_distractors: int, rng: np.random.Generator) -> np.ndarray:
    """(n_distractors,) sorted positions of the distractors in the drop order of all
    ``n_parts + n_distractors`` bodies (uniform), so they land under, among and on the parts."""
    if n_distractors == 0:
        return np.zeros(0, int)
    return np.sort(rng.choice(n_parts + n_distractors, n_distractors, replace=False))


class DistractorSceneWriter:
    """The distractors of one written scene folder, beside its BOP files (which list library
    parts only): ``scene_distractors.json`` (per image a list of ``{name, color, cam_R_m2c,
    cam_t_m2c (mm), vertices_m}``; the shapes are convex, so a mesh is the convex hull of its
    vertices) and ``mask_distractors/NNNNNN.png`` (uint8: j + 1 where distractor j is the
    visible surface, 0 elsewhere)."""

    def __init__(self, scene_dir: str | Path) -> None:
        self.dir = Path(scene_dir)
        (self.dir / "mask_distractors").mkdir(parents=True, exist_ok=True)
        self.rows: dict[str, list[dict]] = {}

    def add(self, im_id: int, distractors: list[ObjectModel], poses: list[np.ndarray], labels: np.ndarray) -> None:
        """``poses``: T_cam_obj (4x4, m) per distractor; ``labels``: (H, W) int16 (-1 = none)."""
        cv2.imwrite(str(self.dir / "mask_distractors" / f"{im_id:06d}.png"), (labels + 1).astype(np.uint8),
                    [cv2.IMWRITE_PNG_COMPRESSION, 1])
        rows = []
        for d, T in zip(distractors, poses):
            R, t = pose_to_bop(T)
            rows.append({"name": d.name, "color": [int(c) for c in d.color], "cam_R_m2c": R, "cam_t_m2c": t,
                         "vertices_m": np.asarray(d.mesh.convex_hull.vertices, float).tolist()})
        self.rows[str(im_id)] = rows

    def close(self) -> None:
        (self.dir / "scene_distractors.json").write_text(json.dumps(self.rows) + "\n")


def read_distractors(scene_dir: str | Path, im_id: int) -> tuple[list[ObjectModel], list[np.ndarray], np.ndarray]:
    """(distractors, T_cam_obj each, (H, W) int16 labels, -1 = none) of image ``im_id`` of a
    scene folder written with distractors; DatasetError when it has none recorded."""
    p = Path(scene_dir) / "scene_distractors.json"
    m = Path(scene_dir) / "mask_distractors" / f"{int(im_id):06d}.png"
    if not p.is_file() or not m.is_file():
        raise DatasetError(f"{scene_dir}: no distractors recorded for image {im_id} (expected {p.name} and {m})")
    rows = json.loads(p.read_text()).get(str(int(im_id)))
    if rows is None:
        raise DatasetError(f"{p}: no entry for image {im_id}")
    models, poses = [], []
    for r in rows:
        mesh = trimesh.convex.convex_hull(np.asarray(r["vertices_m"], float))
        v = np.asarray(mesh.vertices)
        diam = float(np.sqrt(((v[:, None] - v[None]) ** 2).sum(-1).max()))
        models.append(ObjectModel(r["name"], DISTRACTOR_OBJ_ID, mesh, diam, color=np.asarray(r["color"], np.uint8)))
        poses.append(pose_from_bop(r["cam_R_m2c"], r["cam_t_m2c"], f"{p}: image {im_id} {r['name']}"))
    labels = cv2.imread(str(m), cv2.IMREAD_UNCHANGED).astype(np.int16) - 1
    return models, poses, labels

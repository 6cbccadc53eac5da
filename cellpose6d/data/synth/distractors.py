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
without distractors draws nothing and renders what it always rendered.
"""
from __future__ import annotations

import numpy as np
import trimesh

from ...errors import ConfigError
from ...objects.model import ObjectModel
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

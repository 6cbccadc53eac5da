"""The ``upright`` layout: parts standing apart on a horizontal support, as on a table top.

Each part rests in one of its quasi-static stable poses on a plane
(``trimesh.poses.compute_stable_poses``: for every face of the convex hull, where the centre of
mass topples to, and the probability of ending on each sink face when dropped at a uniformly
random orientation, after Goldberg et al., "Part pose statistics", ICRA 1999, as trimesh
implements it), drawn by that probability, turned by a uniform yaw about the vertical and put
at a uniform position on the support. Poses are computed once per mesh and cached per library
(:func:`library_stable_poses`).

Overlap is rejected in 2-D: a part's footprint is the convex hull of its mesh projected onto
the plane, and two footprints must be ``gap_m`` apart along some separating axis (the
separating axis theorem for convex polygons; a lower bound on their distance). Disjoint
footprints mean disjoint vertical prisms, so standing parts cannot interpenetrate in 3-D.

Support: the bin's inner floor when the cell has a bin, else the table top. Frames: ``plane``
= support frame (origin at the support's centre, z up, the resting surface at z = 0);
``T_plane_obj`` of a stable pose puts the part's lowest point at z = 0 and its centre of mass
above the origin.
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial import ConvexHull

from ...cell import Cell
from ...errors import ConfigError
from ...objects.model import ObjectLibrary, ObjectModel
from .config import UprightConfig

_VERTICAL_TOL = np.cos(np.deg2rad(0.5))  # a support tilted more than this is not a table


@dataclass(frozen=True)
class StablePoses:
    """Stable resting poses of one mesh on a plane.

    transforms: (P, 4, 4) T_plane_obj, lowest vertex at z = 0, centre of mass above the origin.
    probs: (P,) landing probabilities, summing to 1, most likely first.
    footprints: P arrays (V_k, 2), the footprint polygon (m, counter-clockwise) in the plane frame.
    """

    transforms: np.ndarray
    probs: np.ndarray
    footprints: tuple[np.ndarray, ...]


def _centre_of_mass(mesh: trimesh.Trimesh) -> np.ndarray:
    """The physics' choice (:func:`cellpose6d.data.synth.physics._shape_of`): the true centre of
    mass of a closed mesh, the bounding-box centre otherwise."""
    return np.asarray(mesh.center_mass if mesh.is_watertight else mesh.bounds.mean(axis=0), float)


def _footprint(points_xy: np.ndarray) -> np.ndarray:
    """(V, 2) counter-clockwise convex hull of (N, 2) points (m)."""
    hull = ConvexHull(points_xy)
    return np.ascontiguousarray(points_xy[hull.vertices])  # scipy orders 2-D hulls counter-clockwise


def stable_poses(mesh: trimesh.Trimesh, min_probability: float = 0.0) -> StablePoses:
    """Stable poses of ``mesh`` (m, object frame) on a horizontal plane; poses less likely than
    ``min_probability`` are dropped and the rest renormalised (the most likely one is always
    kept). Deterministic: the centre of mass is not sampled (``sigma = 0``)."""
    com = _centre_of_mass(mesh)
    Ts, probs = trimesh.poses.compute_stable_poses(mesh, center_mass=com, sigma=0.0, n_samples=1, seed=0)
    if len(probs) == 0:
        raise ConfigError("compute_stable_poses found no resting pose; is the mesh degenerate (flat)?")
    probs = np.asarray(probs, float)
    keep = probs >= min_probability
    keep[0] = True  # sorted most likely first
    Ts, probs = np.asarray(Ts, float)[keep], probs[keep]
    hull_v = np.asarray(mesh.convex_hull.vertices, float)
    out, prints = [], []
    for T in Ts:
        v = hull_v @ T[:3, :3].T + T[:3, 3]
        c = T[:3, :3] @ com + T[:3, 3]
        shift = np.array([-c[0], -c[1], -v[:, 2].min()])  # trimesh leaves its xy and rounds z
        T = T.copy()
        T[:3, 3] += shift
        out.append(T)
        prints.append(_footprint(v[:, :2] + shift[:2]))
    return StablePoses(np.stack(out), probs / probs.sum(), tuple(prints))


# library -> {model name: (mesh, min_probability, StablePoses)}; entries go with their library.
_CACHE: "weakref.WeakKeyDictionary[ObjectLibrary, dict[str, tuple]]" = weakref.WeakKeyDictionary()


def library_stable_poses(library: ObjectLibrary, model: ObjectModel, min_probability: float = 0.0) -> StablePoses:
    """:func:`stable_poses` of a library part, computed on first use and cached on the library
    (keyed by name; recomputed when the name now holds another mesh or another threshold)."""
    per = _CACHE.setdefault(library, {})
    hit = per.get(model.name)
    if hit is None or hit[0] is not model.mesh or hit[1] != min_probability:
        hit = (model.mesh, min_probability, stable_poses(model.mesh, min_probability))
        per[model.name] = hit
    return hit[2]


def support_frame(cell: Cell) -> tuple[np.ndarray, tuple[float, float]]:
    """(T_base_plane 4x4, (half length x, half width y) m) of the support: the bin's inner floor,
    or the table top in a cell without a bin. Raises ConfigError for no support or a tilted one."""
    if cell.bin is not None:
        b = cell.bin
        T = b.T_base_bin @ np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, b.floor], [0, 0, 0, 1.0]])
        half = (b.inner_size[0] / 2, b.inner_size[1] / 2)
    elif cell.table is not None:
        t = cell.table
        T = np.eye(4)
        T[:3, 3] = [t.centre_xy[0], t.centre_xy[1], t.height]
        half = (t.size[0] / 2, t.size[1] / 2)
    else:
        raise ConfigError("the upright layout needs a cell with a bin or a table to stand the parts on")
    if T[2, 2] < _VERTICAL_TOL:
        raise ConfigError(f"the upright layout needs a horizontal support; the bin's floor is tilted "
                          f"{np.degrees(np.arccos(np.clip(T[2, 2], -1, 1))):.1f} deg")
    return T, (float(half[0]), float(half[1]))


def polygon_gap(a: np.ndarray, b: np.ndarray) -> float:
    """Largest separation (m) of two convex polygons (V, 2) along the edge normals of either
    (separating axis theorem): > 0 when they are disjoint, a lower bound on their distance;
    <= 0 when they overlap."""
    best = -np.inf
    for poly in (a, b):
        e = np.roll(poly, -1, axis=0) - poly
        n = np.stack([e[:, 1], -e[:, 0]], axis=1)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-15)
        pa, pb = a @ n.T, b @ n.T  # (Va, E), (Vb, E)
        gap = np.maximum(pb.min(axis=0) - pa.max(axis=0), pa.min(axis=0) - pb.max(axis=0))
        best = max(best, float(gap.max()))
    return best


def _yaw(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


class UprightPlacer:
    """Places parts in stable poses on the cell's support without overlap."""

    def __init__(self, library: ObjectLibrary, cell: Cell, cfg: UprightConfig) -> None:
        self.library, self.cfg = library, cfg.validate()
        self.T_base_plane, self.half = support_frame(cell)
        if min(self.half) <= self.cfg.margin_m:
            raise ConfigError(f"upright.margin_m {self.cfg.margin_m} m leaves no room on a support of "
                              f"{2 * self.half[0]:.3f} x {2 * self.half[1]:.3f} m")

    def poses_of(self, model: ObjectModel, cached: bool = True) -> StablePoses:
        if cached:
            return library_stable_poses(self.library, model, self.cfg.min_probability)
        return stable_poses(model.mesh, self.cfg.min_probability)

    def place(self, models: list[ObjectModel], rng: np.random.Generator, occupied: list[np.ndarray] | None = None,
              cached: bool = True) -> tuple[list[int], list[np.ndarray], list[np.ndarray]]:
        """(indices of ``models`` placed, their T_base_obj, every footprint now occupied (plane
        frame, including ``occupied``)). Each part draws a stable pose, a yaw and a position
        from ``rng`` per attempt; one whose ``attempts`` all collide is left out. ``cached``:
        stable poses from the library cache (False for meshes outside the library)."""
        c = self.cfg
        hx, hy = self.half[0] - c.margin_m, self.half[1] - c.margin_m
        if c.area_m is not None:
            hx, hy = min(hx, c.area_m[0] / 2), min(hy, c.area_m[1] / 2)
        taken = list(occupied or [])
        idx, poses = [], []
        for i, m in enumerate(models):
            sp = self.poses_of(m, cached)
            for _ in range(c.attempts):
                k = int(rng.choice(len(sp.probs), p=sp.probs))
                theta = float(rng.uniform(0.0, 2.0 * np.pi))
                fp = sp.footprints[k] @ _yaw(theta).T
                lo, hi = fp.min(axis=0), fp.max(axis=0)
                u = rng.uniform(0.0, 1.0, 2)
                if hi[0] - lo[0] > 2 * hx or hi[1] - lo[1] > 2 * hy:
                    continue  # this pose at this yaw does not fit on the support
                xy = np.array([-hx - lo[0] + u[0] * (2 * hx - hi[0] + lo[0]),
                               -hy - lo[1] + u[1] * (2 * hy - hi[1] + lo[1])])
                fp = fp + xy
                if any(polygon_gap(fp, o) < c.gap_m for o in taken):
                    continue
                T_plane = np.eye(4)
                T_plane[:2, :2] = _yaw(theta)
                T_plane[:2, 3] = xy
                idx.append(i)
                poses.append(self.T_base_plane @ T_plane @ sp.transforms[k])
                taken.append(fp)
                break
        return idx, poses, taken

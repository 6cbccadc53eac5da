"""Physics drop of parts into the bin (pybullet, headless) + interpenetration check.

Why pybullet rather than trimesh stable poses: bin picking is about piles (parts leaning
on each other and on walls); stable poses on a plane + collision rejection only gives
isolated parts lying flat. Parts collide as convex hulls: a rigid body on a flat support
rests on its hull, so single-part resting poses are exact; in a pile hulls are slightly
conservative (no nesting into concavities) but never let real parts interpenetrate.
Settled poses are then checked on the true meshes (Open3D signed distance of surface
samples) and a pile whose parts penetrate more than ``max_penetration_m`` is re-dropped.

Bullet reports the pose of the centre-of-mass frame; collision shapes are therefore built
around the mesh's centre of mass and the object-frame pose recovered as
``T_base_obj = T_base_com @ Translate(-com)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d.core as o3c
import pybullet as pb
import trimesh

from ...cell import Cell
from ...errors import ConfigError
from ...objects.model import ObjectModel
from ...render.model_crop import mesh_scene
from .config import PhysicsConfig


@dataclass
class _BodyShape:
    hull_vertices: np.ndarray  # (V, 3) hull vertices around the centre of mass (m)
    com: np.ndarray            # (3,) centre of mass in the object frame
    mass: float
    half_height: float         # bounding-sphere radius about the COM (spawn spacing)


def _shape_of(model: ObjectModel, density: float) -> _BodyShape:
    m = model.mesh
    com = np.asarray(m.center_mass if m.is_watertight else m.bounds.mean(axis=0), float)
    hull = m.convex_hull
    v = np.asarray(hull.vertices, float) - com
    vol = float(m.volume) if m.is_watertight and m.volume > 0 else float(hull.volume)
    return _BodyShape(v, com, max(vol * density, 1e-3), float(np.linalg.norm(v, axis=1).max()))


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniform random rotation (3x3) from a normalised Gaussian quaternion."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return trimesh.transformations.quaternion_matrix(q)[:3, :3]


class PhysicsDropper:
    """Drops parts into the cell's bin with pybullet (one DIRECT client, reused)."""

    def __init__(self, cell: Cell, cfg: PhysicsConfig) -> None:
        if cell.bin is None:
            raise ConfigError("the synthetic generator needs a cell with a bin (cell.bin is None)")
        self.cell, self.cfg = cell, cfg
        self.client = pb.connect(pb.DIRECT)
        self._shapes: dict[int, tuple[trimesh.Trimesh, _BodyShape]] = {}

    def close(self) -> None:
        if self.client is not None and pb.isConnected(self.client):
            pb.disconnect(self.client)
        self.client = None

    def __del__(self) -> None:  # pragma: no cover - interpreter shutdown order varies
        try:
            self.close()
        except Exception:
            pass

    def _shape(self, model: ObjectModel) -> _BodyShape:
        """Cached by mesh identity (holding the mesh, so its id is not reused while cached):
        generated distractors are new meshes in every pile, so the cache is bounded."""
        hit = self._shapes.get(id(model.mesh))
        if hit is None or hit[0] is not model.mesh:
            if len(self._shapes) > 256:
                self._shapes.clear()
            hit = (model.mesh, _shape_of(model, self.cfg.density))
            self._shapes[id(model.mesh)] = hit
        return hit[1]

    def _static(self) -> None:
        c, cid = self.cell, self.client
        for size, T in c.bin.boxes():
            self._add_box(size, T, cid)
        if c.table is not None:
            self._add_box(*c.table.box(), cid)

    def _add_box(self, size: np.ndarray, T: np.ndarray, cid: int) -> None:
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=(np.asarray(size) / 2).tolist(), physicsClientId=cid)
        q = _quat_xyzw(T[:3, :3])
        b = pb.createMultiBody(0, col, -1, T[:3, 3].tolist(), q, physicsClientId=cid)
        pb.changeDynamics(b, -1, lateralFriction=self.cfg.friction, restitution=self.cfg.restitution,
                          physicsClientId=cid)

    def drop(self, models: list[ObjectModel], rng: np.random.Generator) -> list[np.ndarray]:
        """Simulate one drop; returns T_base_obj (4x4) per model, in the order given. Parts
        that left the bin are still returned: filter them with :meth:`inside_bin`."""
        cid, cfg, b = self.client, self.cfg, self.cell.bin
        pb.resetSimulation(physicsClientId=cid)
        pb.setGravity(0, 0, -9.81, physicsClientId=cid)
        pb.setPhysicsEngineParameter(fixedTimeStep=cfg.time_step, numSolverIterations=30,
                                     deterministicOverlappingPairs=1, physicsClientId=cid)
        self._static()
        L, W, H = b.inner_size
        T_bin = b.T_base_bin
        z = b.floor
        bodies, shapes = [], []
        for m in models:
            s = self._shape(m)
            r = s.half_height
            z += r + cfg.spawn_gap_m / 2
            mx, my = max(L / 2 - r, 0.0), max(W / 2 - r, 0.0)
            p_bin = np.array([rng.uniform(-mx, mx), rng.uniform(-my, my), z])
            z += r + cfg.spawn_gap_m / 2
            p = T_bin[:3, :3] @ p_bin + T_bin[:3, 3]
            col = pb.createCollisionShape(pb.GEOM_MESH, vertices=s.hull_vertices.tolist(), physicsClientId=cid)
            body = pb.createMultiBody(s.mass, col, -1, p.tolist(), _quat_xyzw(random_rotation(rng)),
                                      physicsClientId=cid)
            pb.changeDynamics(body, -1, lateralFriction=cfg.friction, restitution=cfg.restitution,
                              rollingFriction=0.0005, spinningFriction=0.0005, collisionMargin=0.0,
                              physicsClientId=cid)
            bodies.append(body); shapes.append(s)
        for step in range(cfg.max_steps):
            pb.stepSimulation(physicsClientId=cid)
            if step >= cfg.min_steps and step % 20 == 0 and self._at_rest(bodies):
                break
        out = []
        for body, s in zip(bodies, shapes):
            p, q = pb.getBasePositionAndOrientation(body, physicsClientId=cid)
            T = np.eye(4)
            T[:3, :3] = np.asarray(pb.getMatrixFromQuaternion(q)).reshape(3, 3)
            T[:3, 3] = p
            T_com_obj = np.eye(4)
            T_com_obj[:3, 3] = -s.com
            out.append(T @ T_com_obj)
        return out

    def _at_rest(self, bodies: list[int]) -> bool:
        for body in bodies:
            v, w = pb.getBaseVelocity(body, physicsClientId=self.client)
            if np.linalg.norm(v) > self.cfg.rest_lin_vel or np.linalg.norm(w) > self.cfg.rest_ang_vel:
                return False
        return True

    def inside_bin(self, model: ObjectModel, T_base_obj: np.ndarray) -> bool:
        """True when the part's centre lies within the bin's inner box (not fallen out) and its
        hull has not sunk into the floor or walls by more than ``max_penetration_m`` (a
        tunnelling body in the solver)."""
        b = self.cell.bin
        T_bin_obj = np.linalg.inv(b.T_base_bin) @ T_base_obj
        s = self._shape(model)
        c = T_bin_obj[:3, :3] @ s.com + T_bin_obj[:3, 3]
        L, W, H = b.inner_size
        if not (abs(c[0]) <= L / 2 and abs(c[1]) <= W / 2 and b.floor <= c[2] <= b.floor + H + 0.2):
            return False
        v = (s.hull_vertices + s.com) @ T_bin_obj[:3, :3].T + T_bin_obj[:3, 3]
        tol = self.cfg.max_penetration_m
        outside = (np.abs(v[:, 0]) > L / 2 + tol) | (np.abs(v[:, 1]) > W / 2 + tol)
        in_wall = outside & (v[:, 2] < b.floor + H)  # beyond a wall's inner face, below its rim
        return bool(v[:, 2].min() >= b.floor - tol and not in_wall.any())

    # -- interpenetration of the true meshes ---------------------------------------------
    def max_penetration(self, models: list[ObjectModel], poses: list[np.ndarray], n_points: int = 400) -> float:
        """Largest depth (m) of any part's surface samples inside another part (true meshes)."""
        worst = 0.0
        for i, (ma, Ta) in enumerate(zip(models, poses)):
            pa = _samples(ma, n_points)
            ca, ra = transform(Ta, ma.mesh.bounds.mean(axis=0)), ma.diameter / 2
            for j, (mb, Tb) in enumerate(zip(models, poses)):
                if i == j:
                    continue
                cb, rb = transform(Tb, mb.mesh.bounds.mean(axis=0)), mb.diameter / 2
                if np.linalg.norm(ca - cb) > ra + rb:
                    continue
                T_b_a = np.linalg.inv(Tb) @ Ta
                q = (pa @ T_b_a[:3, :3].T + T_b_a[:3, 3]).astype(np.float32)
                sd = mesh_scene(mb.mesh).compute_signed_distance(o3c.Tensor(q)).numpy()
                worst = max(worst, float(-sd.min()))
        return worst


def _samples(m: ObjectModel, n: int) -> np.ndarray:
    if len(m.points) >= n:
        return np.asarray(m.points[:: max(1, len(m.points) // n)], float)
    return np.asarray(m.mesh.vertices, float)


def transform(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return T[:3, :3] @ np.asarray(p, float) + T[:3, 3]


def _quat_xyzw(R: np.ndarray) -> list[float]:
    M = np.eye(4)
    M[:3, :3] = R
    w, x, y, z = trimesh.transformations.quaternion_from_matrix(M)
    return [float(x), float(y), float(z), float(w)]

"""Scene sampling: the cell's static geometry as meshes, camera poses and intrinsics.

World frame = robot base (z up). The bin and table come from :class:`cellpose6d.cell.Cell`.
"""
from __future__ import annotations

import numpy as np
import trimesh

from ...cell import BinGeometry, Cell, TableGeometry
from ...types import CameraIntrinsics
from .config import CameraConfig


def box_mesh(size: np.ndarray, T_base_box: np.ndarray) -> trimesh.Trimesh:
    """Box of ``size`` (m) centred at pose ``T_base_box``."""
    return trimesh.creation.box(extents=np.asarray(size, float), transform=np.asarray(T_base_box, float))


def bin_mesh(b: BinGeometry) -> trimesh.Trimesh:
    """The bin's 5 boxes concatenated into one (open-box) mesh in the base frame."""
    return trimesh.util.concatenate([box_mesh(s, T) for s, T in b.boxes()])


def table_mesh(t: TableGeometry) -> trimesh.Trimesh:
    s, T = t.box()
    return box_mesh(s, T)


def static_meshes(cell: Cell) -> tuple[list[trimesh.Trimesh], list[str]]:
    """(meshes in base frame, names) of the cell's static geometry: bin and/or table."""
    meshes, names = [], []
    if cell.bin is not None:
        meshes.append(bin_mesh(cell.bin)); names.append("bin")
    if cell.table is not None:
        meshes.append(table_mesh(cell.table)); names.append("table")
    return meshes, names


def look_at(eye: np.ndarray, target: np.ndarray, roll: float, level: bool = False) -> np.ndarray:
    """T_base_cam of a camera at ``eye`` whose optical axis (+z) points at ``target``,
    rotated by ``roll`` (rad) about that axis. Image "up" (-y) is as close as possible to
    base +x before the roll (any fixed choice works when the roll is uniform), or with
    ``level`` to base +z (a level horizon; not for axes within 1 deg of vertical, which keep +x)."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    if level and abs(z[2]) < np.cos(np.deg2rad(1.0)):
        ref = np.array([0.0, 0.0, 1.0])
    else:
        ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    y = -(ref - z * (ref @ z))  # image down = -ref projected onto the image plane
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    R = np.stack([x, y, z], axis=1)
    c, s = np.cos(roll), np.sin(roll)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = R @ Rz
    T[:3, 3] = eye
    return T


def sample_intrinsics(cfg: CameraConfig, rng: np.random.Generator) -> CameraIntrinsics:
    """Random pinhole intrinsics for a ``cfg.width x cfg.height`` image (see CameraConfig)."""
    s = cfg.width / 640.0
    fx = rng.uniform(*cfg.fx_range) * s
    fy = fx * (1.0 + rng.normal(0.0, cfg.aspect_jitter))
    cx = np.clip((cfg.width - 1) / 2.0 + rng.normal(0.0, cfg.pp_jitter_px) * s, 0, cfg.width)
    cy = np.clip((cfg.height - 1) / 2.0 + rng.normal(0.0, cfg.pp_jitter_px) * s, 0, cfg.height)
    return CameraIntrinsics(float(fx), float(fy), float(cx), float(cy), cfg.width, cfg.height)


def sample_camera(cell: Cell, cfg: CameraConfig, rng: np.random.Generator) -> np.ndarray:
    """T_base_cam above the bin: looks at the bin floor centre (+ jitter) from a distance
    uniform in ``cfg.distance_m``, tilted from vertical by ``cfg.min_tilt_deg`` to
    ``cfg.max_tilt_deg`` (uniform over that band of the sphere), rolled uniformly in
    ``cfg.roll_deg`` (about a level horizon with ``cfg.level_roll``)."""
    if cell.bin is not None:
        T_bin = cell.bin.T_base_bin
        target = T_bin[:3, 3] + T_bin[:3, 2] * cell.bin.floor
    elif cell.table is not None:
        target = np.array([cell.table.centre_xy[0], cell.table.centre_xy[1], cell.table.height])
    else:
        target = np.zeros(3)
    target = target + np.array([*rng.uniform(-cfg.target_jitter_m, cfg.target_jitter_m, 2), 0.0])
    cos_max = np.cos(np.deg2rad(cfg.max_tilt_deg))
    cos_t = rng.uniform(cos_max, np.cos(np.deg2rad(cfg.min_tilt_deg)))
    phi = rng.uniform(0, 2 * np.pi)
    sin_t = np.sqrt(max(0.0, 1 - cos_t ** 2))
    direction = np.array([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t])  # target -> eye
    d = rng.uniform(*cfg.distance_m)
    roll = np.deg2rad(rng.uniform(*cfg.roll_deg))
    return look_at(target + d * direction, target, roll, level=cfg.level_roll)

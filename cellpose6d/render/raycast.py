"""Depth / instance-id / normal rendering by ray casting (Open3D ``RaycastingScene``).

One ray per pixel through the pixel centre convention of
:func:`cellpose6d.geometry.transforms.backproject`: pixel (u, v) looks along
``((u - cx) / fx, (v - cy) / fy, 1)`` in the camera frame. Directions keep z = 1, so
Embree's hit distance ``t_hit`` (measured in units of the direction length) *is* the
camera-frame z: no ray-length-to-z conversion can go wrong.

Open3D scenes are static (no per-geometry transforms), so a scene is built from the
posed vertices. :class:`Renderer` keeps the meshes as float32/uint32 arrays and caches the
last built scene keyed by the poses, so several camera views of the same posed scene
(``T_cam_world`` given, poses in the world frame) reuse one BVH.

ids: ``k >= 0`` = index into ``meshes``; ``-1`` = background (no hit);
``-2 - j`` = the j-th mesh of ``extra_static``.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import open3d as o3d
import open3d.core as o3c
import trimesh

from ..errors import InputError, ModelError
from ..types import CameraIntrinsics
from .model_crop import points_box

BACKGROUND_ID = -1


@dataclass
class RenderOutput:
    """depth: (H, W) float32 camera-frame z in metres, 0 = no hit.
    ids: (H, W) int32 (see module doc). normals: (H, W, 3) float32 unit triangle normals in
    the camera frame (as wound in the mesh; outward for a consistently wound closed mesh),
    zeros where there is no hit."""

    depth: np.ndarray
    ids: np.ndarray
    normals: np.ndarray


def _check_pose(T: np.ndarray, what: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError(f"{what}: expected a finite 4x4 pose, got shape {T.shape}")
    return T


def _mesh_arrays(m: trimesh.Trimesh, what: str) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(m, trimesh.Trimesh):
        raise InputError(f"{what}: expected a trimesh.Trimesh, got {type(m).__name__}")
    v = np.asarray(m.vertices, dtype=np.float64)
    f = np.asarray(m.faces, dtype=np.uint32)
    if v.size == 0 or f.size == 0:
        raise ModelError(f"{what}: mesh is empty; expected a triangle mesh")
    return v, f


def pixel_xy(K: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Separable ray coordinates: x(u) = (u - cx) / fx  (W,), y(v) = (v - cy) / fy  (H,)."""
    return (np.arange(K.width) - K.cx) / K.fx, (np.arange(K.height) - K.cy) / K.fy


class Renderer:
    """Ray-casting renderer for a fixed list of meshes (metres, object frames).

    ``render(poses, K)`` with ``poses[k] = T_cam_obj`` (or ``T_world_obj`` when
    ``T_cam_world`` is given). ``len(poses)`` may be smaller than ``len(meshes)`` only if
    ``visible`` selects which meshes to draw.
    """

    def __init__(self, meshes: list[trimesh.Trimesh], nthreads: int = 0) -> None:
        self._arrays = [_mesh_arrays(m, f"meshes[{i}]") for i, m in enumerate(meshes)]
        self.nthreads = int(nthreads)
        self._scene_key: bytes | None = None
        self._scene: o3d.t.geometry.RaycastingScene | None = None
        self._geom_to_id: np.ndarray = np.zeros(0, dtype=np.int32)
        self._alone: dict[int, tuple] = {}

    def __len__(self) -> int:
        return len(self._arrays)

    # -- scene ---------------------------------------------------------------------------
    def _build_scene(self, poses: list[np.ndarray], extra_static: list[trimesh.Trimesh] | None,
                     visible: list[int] | None) -> None:
        idx = list(range(len(self._arrays))) if visible is None else [int(i) for i in visible]
        if len(poses) != len(idx):
            raise InputError(f"got {len(poses)} poses for {len(idx)} meshes; expected one T_cam_obj per mesh")
        for i in idx:
            if not 0 <= i < len(self._arrays):
                raise InputError(f"visible index {i} outside 0..{len(self._arrays) - 1}")
        poses = [_check_pose(T, f"poses[{j}]") for j, T in enumerate(poses)]
        statics = [_mesh_arrays(m, f"extra_static[{j}]") for j, m in enumerate(extra_static or [])]
        h = hashlib.sha1()
        h.update(np.asarray(idx, dtype=np.int64).tobytes())
        for T in poses:
            h.update(T.tobytes())
        for v, f in statics:
            h.update(v.tobytes()); h.update(f.tobytes())
        key = h.digest()
        if key == self._scene_key:
            return
        scene = o3d.t.geometry.RaycastingScene()
        gid_map: dict[int, int] = {}
        for i, T in zip(idx, poses):
            v, f = self._arrays[i]
            vp = (v @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
            g = scene.add_triangles(o3c.Tensor(vp), o3c.Tensor(f))
            gid_map[int(g)] = i
        for j, (v, f) in enumerate(statics):
            g = scene.add_triangles(o3c.Tensor(v.astype(np.float32)), o3c.Tensor(f))
            gid_map[int(g)] = -2 - j
        lut = np.full(max(gid_map) + 1 if gid_map else 1, BACKGROUND_ID, dtype=np.int32)
        for g, i in gid_map.items():
            lut[g] = i
        self._scene, self._scene_key, self._geom_to_id = scene, key, lut

    def _rays_world(self, K: CameraIntrinsics, T_cam_world: np.ndarray,
                    box: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """(h, w, 6) float32 rays in the world frame through the pixels of ``box`` (u0, v0, u1,
        v1, end exclusive; default the whole image); direction = R_world_cam (x(u), y(v), 1)."""
        u0, v0, u1, v1 = (0, 0, K.width, K.height) if box is None else box
        T_world_cam = np.linalg.inv(T_cam_world)
        R, o = T_world_cam[:3, :3], T_world_cam[:3, 3]
        xu, yv = pixel_xy(K)
        xu, yv = xu[u0:u1], yv[v0:v1]
        rays = np.empty((v1 - v0, u1 - u0, 6), dtype=np.float32)
        rays[..., :3] = o
        for i in range(3):  # separable: no (H, W, 3) @ R matmul needed
            rays[..., 3 + i] = (R[i, 0] * xu)[None, :] + (R[i, 1] * yv + R[i, 2])[:, None]
        return rays

    # -- casting -------------------------------------------------------------------------
    def _cast(self, rays: np.ndarray, T_cam_world: np.ndarray) -> dict[str, np.ndarray]:
        """Cast world-frame rays (..., 6) whose camera-frame directions have z = 1."""
        R_world_cam = np.linalg.inv(T_cam_world)[:3, :3]
        ans = self._scene.cast_rays(o3c.Tensor(rays), nthreads=self.nthreads)  # type: ignore[union-attr]
        t = ans["t_hit"].numpy()
        gid = ans["geometry_ids"].numpy()
        hit = np.isfinite(t)
        ids = self._geom_to_id[np.where(hit, gid, 0)]
        ids[~hit] = BACKGROUND_ID
        depth = np.where(hit, t, np.float32(0.0)).astype(np.float32, copy=False)
        n = ans["primitive_normals"].numpy() @ R_world_cam.astype(np.float32)  # world -> camera: R^T n
        n[~hit] = 0.0
        return {"depth": depth, "ids": ids.astype(np.int32, copy=False), "normals": n}

    def render(self, poses: list[np.ndarray], K: CameraIntrinsics,
               extra_static: list[trimesh.Trimesh] | None = None,
               T_cam_world: np.ndarray | None = None,
               visible: list[int] | None = None) -> RenderOutput:
        """Render depth, ids and normals.

        Args:
            poses: one 4x4 pose per mesh (T_cam_obj; T_world_obj if ``T_cam_world`` given).
            K: intrinsics (sets the image size).
            extra_static: meshes already in the poses' frame (e.g. bin and table), ids -2, -3, ...
            T_cam_world: 4x4 camera extrinsic; default identity (poses are camera-frame).
            visible: indices of the meshes the poses belong to (default: all meshes).
        """
        if not isinstance(K, CameraIntrinsics):
            raise InputError(f"K must be a CameraIntrinsics, got {type(K).__name__}")
        self._build_scene(list(poses), extra_static, visible)
        Tcw = np.eye(4) if T_cam_world is None else _check_pose(T_cam_world, "T_cam_world")
        out = self._cast(self._rays_world(K, Tcw), Tcw)
        return RenderOutput(out["depth"], out["ids"], out["normals"])

    def render_alone(self, index: int, pose: np.ndarray, K: CameraIntrinsics,
                     T_cam_world: np.ndarray | None = None) -> tuple[np.ndarray, tuple[int, int, int, int]]:
        """Mask of mesh ``index`` rendered alone (no occluders).

        Only the rays inside the projected bounding box of the posed mesh are cast, so this
        is cheap for small parts; the one-mesh scene is cached per (index, pose), so several
        views of a world-frame pose reuse it. Returns ((h, w) bool mask of the box,
        (u0, v0, u1, v1) box in pixels, exclusive end); an empty box when out of view.
        """
        Tcw = np.eye(4) if T_cam_world is None else _check_pose(T_cam_world, "T_cam_world")
        pose = _check_pose(pose, "pose")
        if not 0 <= int(index) < len(self._arrays):
            raise InputError(f"mesh index {index} outside 0..{len(self._arrays) - 1}")
        v, f = self._arrays[index]
        key = pose.tobytes()
        cached = self._alone.get(index)
        if cached is None or cached[0] != key:
            vw = v @ pose[:3, :3].T + pose[:3, 3]
            sc = o3d.t.geometry.RaycastingScene()
            sc.add_triangles(o3c.Tensor(vw.astype(np.float32)), o3c.Tensor(f))
            cached = self._alone[index] = (key, sc, vw)
        _, scene, vw = cached
        # the full image when the part straddles the camera plane
        box = points_box(vw @ Tcw[:3, :3].T + Tcw[:3, 3], K, margin_px=1)
        if box is None or box[2] <= box[0] or box[3] <= box[1]:
            return np.zeros((0, 0), bool), (0, 0, 0, 0)
        # a few thousand rays: one thread beats the thread-pool start-up
        t = scene.cast_rays(o3c.Tensor(self._rays_world(K, Tcw, box)), nthreads=1)["t_hit"].numpy()
        return np.isfinite(t), box


def render_depth(meshes: list[trimesh.Trimesh], poses: list[np.ndarray],
                 K: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W) float32 metres (z, 0 = no hit) and ids (H, W) int32 (index into
    ``meshes``, -1 = background) of ``meshes`` at ``poses`` (T_cam_obj, 4x4, metres)."""
    out = Renderer(meshes).render(poses, K)
    return out.depth, out.ids

"""One model alone, ray-cast in a pixel box: the cached per-mesh ray-casting scene, the
pixel box of projected points (``points_box``; of a posed mesh's bounding box,
``projected_box``) and the mesh's depth crop (with its normals: ``render_model_crop_normals``).
Used by depth verification, the collision stage (and the scene's signed distances), the
colour-edge verifier, the renderer's one-mesh masks, the synthetic scenes' interpenetration
check and the profiler's VSD.

The rays are cast in the object frame, so one Open3D ``RaycastingScene`` per mesh serves
every pose. Depth is camera z in metres (0 = no hit); poses are 4x4 ``T_cam_obj``.
"""
from __future__ import annotations

import numpy as np
import open3d as o3d
import open3d.core as o3c
import trimesh

from ..geometry.memo import memo_open, memoised
from ..types import CameraIntrinsics

_SCENES: dict[int, tuple[trimesh.Trimesh, o3d.t.geometry.RaycastingScene]] = {}
def mesh_scene(mesh: trimesh.Trimesh) -> o3d.t.geometry.RaycastingScene:
    """Cached RaycastingScene of ``mesh`` in its own (object) frame; keyed by id(mesh) and
    holding a reference to the mesh so the id is not reused while cached."""
    hit = _SCENES.get(id(mesh))
    if hit is not None and hit[0] is mesh:
        return hit[1]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3c.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                        o3c.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))
    if len(_SCENES) > 256:  # bounded cache: libraries are small, but never grow without limit
        _SCENES.clear()
    _SCENES[id(mesh)] = (mesh, scene)
    return scene


def points_box(pc: np.ndarray, K: CameraIntrinsics, margin_px: int) -> tuple[int, int, int, int] | None:
    """(u0, v0, u1, v1) pixel box (end exclusive) of camera-frame points ``pc`` (N, 3) m,
    widened by ``margin_px`` (``floor(min) - margin`` to ``ceil(max) + margin + 1``) and
    clipped to the image; the full image when some points are at or behind the camera plane
    (z <= 1e-6); None when all are. May be empty (u1 <= u0 or v1 <= v0): points out of view."""
    front = pc[:, 2] > 1e-6
    if not front.any():
        return None
    if not front.all():
        return (0, 0, K.width, K.height)
    u = K.fx * pc[:, 0] / pc[:, 2] + K.cx
    v = K.fy * pc[:, 1] / pc[:, 2] + K.cy

    def clip(x: float, hi: int) -> int:
        return int(min(max(float(x), 0.0), hi))

    return (clip(np.floor(u.min()) - margin_px, K.width), clip(np.floor(v.min()) - margin_px, K.height),
            clip(np.ceil(u.max()) + margin_px + 1, K.width), clip(np.ceil(v.max()) + margin_px + 1, K.height))


_CORNERS: dict[int, tuple[trimesh.Trimesh, np.ndarray]] = {}
_BOUNDS: dict[int, tuple[trimesh.Trimesh, np.ndarray]] = {}


def mesh_bounds(mesh: trimesh.Trimesh) -> np.ndarray:
    """(2, 3) ``mesh.bounds`` (object frame, m; read-only), cached per mesh like mesh_scene:
    trimesh re-hashes the vertices to validate its cache at every access (~50 us here)."""
    hit = _BOUNDS.get(id(mesh))
    if hit is not None and hit[0] is mesh:
        return hit[1]
    b = np.array(mesh.bounds, dtype=np.float64)
    b.flags.writeable = False
    if len(_BOUNDS) > 256:
        _BOUNDS.clear()
    _BOUNDS[id(mesh)] = (mesh, b)
    return b


def _box_corners(mesh: trimesh.Trimesh) -> np.ndarray:
    """(8, 3) corners of the mesh's bounding box (object frame), cached per mesh like mesh_scene."""
    hit = _CORNERS.get(id(mesh))
    if hit is not None and hit[0] is mesh:
        return hit[1]
    lo, hi = mesh_bounds(mesh)
    c = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    if len(_CORNERS) > 256:
        _CORNERS.clear()
    _CORNERS[id(mesh)] = (mesh, c)
    return c


def projected_box(mesh: trimesh.Trimesh, T_cam_obj: np.ndarray, K: CameraIntrinsics,
                  margin_px: int = 2) -> tuple[int, int, int, int] | None:
    """(u0, v0, u1, v1) pixel box (end exclusive) covering the posed mesh's bounding box;
    the full image when the box straddles the camera plane; None when it is behind the
    camera or out of view."""
    box = points_box(_box_corners(mesh) @ T_cam_obj[:3, :3].T + T_cam_obj[:3, 3], K, margin_px)
    if box is None or box[2] <= box[0] or box[3] <= box[1]:
        return None
    return box


def grid_start(a: int, stride: int) -> int:
    """The first multiple of ``stride`` at or after pixel ``a``."""
    return -(-int(a) // stride) * stride


def grid_slices(box: tuple[int, int, int, int], stride: int = 1) -> tuple[slice, slice]:
    """(rows, columns) slices of the pixels of ``box`` on the ``stride`` grid (every pixel
    whose row and column are multiples of ``stride``): the pixels a render with that stride
    holds, e.g. ``depth[grid_slices(box, s)]`` beside it."""
    u0, v0, u1, v1 = box
    return slice(grid_start(v0, stride), v1, stride), slice(grid_start(u0, stride), u1, stride)


def _crop_rays(T_cam_obj: np.ndarray, K: CameraIntrinsics, box: tuple[int, int, int, int],
               stride: int = 1) -> np.ndarray:
    """(h, w, 6) float32 object-frame rays (origin, direction) of the pixels in ``box`` on
    the ``stride`` grid (see ``grid_slices``); the directions are the camera rays with z = 1
    rotated into the object frame, so the hit distance is camera z."""
    u0, v0, u1, v1 = box
    du = (np.arange(grid_start(u0, stride), u1, stride, dtype=np.float64) - K.cx) / K.fx
    dv = (np.arange(grid_start(v0, stride), v1, stride, dtype=np.float64) - K.cy) / K.fy
    R = T_cam_obj[:3, :3].T  # R_obj_cam
    rays = np.empty((len(dv), len(du), 6), dtype=np.float32)
    rays[..., :3] = -R @ T_cam_obj[:3, 3]
    # (du, dv, 1) rotated, one component at a time from its row and column terms (the same
    # sums, in the same order, as the (h, w, 3) x (3, 3) product; a third of its time).
    # The rotation keeps the length: t_hit stays camera z.
    for i in range(3):
        rays[..., 3 + i] = (du[None, :] * R[i, 0] + dv[:, None] * R[i, 1]) + R[i, 2]
    return rays


def _cast_crop(mesh: trimesh.Trimesh, T_cam_obj: np.ndarray, K: CameraIntrinsics,
               box: tuple[int, int, int, int] | None, stride: int = 1
               ) -> tuple[dict, tuple[int, int, int, int]] | None:
    if box is None:
        box = projected_box(mesh, T_cam_obj, K)
        if box is None:
            return None
    return mesh_scene(mesh).cast_rays(o3c.Tensor(_crop_rays(T_cam_obj, K, box, stride))), box


def render_model_crop(mesh: trimesh.Trimesh, T_cam_obj: np.ndarray, K: CameraIntrinsics,
                      box: tuple[int, int, int, int] | None = None, stride: int = 1
                      ) -> tuple[np.ndarray, tuple[int, int, int, int]] | None:
    """Depth (h, w) float32 camera z in metres (0 = no hit) of ``mesh`` alone at ``T_cam_obj``
    inside pixel box ``box`` (default: its projected bounding box), with the box. The rays
    are cast in the object frame so the cached per-mesh scene is reused for every pose, and
    only inside the projected bounding box (no ray outside it can hit; a pixel's ray does not
    depend on the box). Returns None when the part is out of view and no ``box`` is given.
    ``stride`` > 1: only the box's pixels on the ``stride`` grid (``grid_slices(box,
    stride)``), 1 / stride^2 of the rays. Inside a
    :func:`~cellpose6d.geometry.memo.call_memo` block (one pipeline call: verification and
    the collision scene render the chosen poses alike) each (mesh, pose, intrinsics, stride)
    is cast once and the depth without ``box`` is the memoised array (read-only)."""
    s = max(1, int(stride))
    r = _render_projected(mesh, T_cam_obj, K, s)
    if box is None:
        return r
    rows, cols = grid_slices(box, s)
    out = np.zeros((len(range(rows.start, rows.stop, s)), len(range(cols.start, cols.stop, s))), np.float32)
    if r is not None:
        R, rbox = r
        r_rows, r_cols = grid_slices(rbox, s)
        # the grid pixels both boxes hold, as index ranges into each
        x0, y0 = max(cols.start, r_cols.start), max(rows.start, r_rows.start)
        x1, y1 = min(cols.stop, r_cols.stop), min(rows.stop, r_rows.stop)
        if x1 > x0 and y1 > y0:
            nx, ny = len(range(x0, x1, s)), len(range(y0, y1, s))
            i, j = (y0 - rows.start) // s, (x0 - cols.start) // s
            a, b = (y0 - r_rows.start) // s, (x0 - r_cols.start) // s
            out[i:i + ny, j:j + nx] = R[a:a + ny, b:b + nx]
    return out, box


def _render_projected(mesh: trimesh.Trimesh, T_cam_obj: np.ndarray, K: CameraIntrinsics, stride: int = 1
                      ) -> tuple[np.ndarray, tuple[int, int, int, int]] | None:
    """render_model_crop in the projected bounding box (once per call within a call_memo)."""
    key = ("render_projected", id(mesh), np.ascontiguousarray(T_cam_obj, np.float64).tobytes(),
           K.fx, K.fy, K.cx, K.cy, K.width, K.height, stride)
    return memoised(key, (mesh,), lambda: _cast_projected(mesh, T_cam_obj, K, frozen=memo_open(), stride=stride))


def _cast_projected(mesh: trimesh.Trimesh, T_cam_obj: np.ndarray, K: CameraIntrinsics, frozen: bool,
                    stride: int = 1) -> tuple[np.ndarray, tuple[int, int, int, int]] | None:
    r = _cast_crop(mesh, T_cam_obj, K, None, stride)
    if r is None:
        return None
    t = r[0]["t_hit"].numpy()
    R = np.where(np.isfinite(t), t, 0.0).astype(np.float32)
    R.flags.writeable = not frozen  # a memoised depth is shared by every stage of the call
    return R, r[1]


def render_model_crop_normals(mesh: trimesh.Trimesh, T_cam_obj: np.ndarray, K: CameraIntrinsics,
                              box: tuple[int, int, int, int] | None = None
                              ) -> tuple[np.ndarray, np.ndarray, tuple[int, int, int, int]] | None:
    """As :func:`render_model_crop`, also with the hit triangles' unit normals: (depth (h, w)
    float32 m, normals (h, w, 3) float32 in the camera frame (zeros where no hit), box)."""
    r = _cast_crop(mesh, T_cam_obj, K, box)
    if r is None:
        return None
    ans, box = r
    t = ans["t_hit"].numpy()
    hit = np.isfinite(t)
    normals = ans["primitive_normals"].numpy() @ T_cam_obj[:3, :3].T.astype(np.float32)
    normals[~hit] = 0.0
    return np.where(hit, t, 0.0).astype(np.float32), normals.astype(np.float32), box

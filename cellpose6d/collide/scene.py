"""Collision scene of one frame (python-fcl), in the camera frame, and pose plausibility.

Contents:

* **static geometry**: the bin's 5 boxes and the table box of the cell (base frame, moved
  to the camera frame with ``T_base_cam``), as fcl ``Box`` primitives (solid volumes).
  Without a ``T_base_cam`` the static geometry is skipped (note in ``notes``).
* **observed surface**: a BVH mesh triangulated from the depth map sampled every
  ``stride`` pixels. Removed before triangulation: the pixels of every part represented by
  a posed mesh (its mask and its rendered silhouette, dilated by ``mask_dilate_px``) and the
  pixels the static geometry explains (observed depth within ``static_explain_tol_m`` of
  the ray-cast bin/table, or ``static_explain_noise_k`` x the observed floor's own noise
  where that is larger, up to ``static_explain_max_m``); quads spanning a depth jump larger than
  ``max(jump_abs_m, jump_rel * pixel footprint)`` are skipped. What is left is the
  unexplained clutter (hidden parts, unsegmented things), kept small so the BVH build
  (about 5 us per triangle here) stays cheap.
* **parts**: every posed part as a BVH of its mesh (one BVH per mesh, cached and shared
  between instances: python-fcl never frees a geometry through its objects).

fcl BVH meshes are surfaces, so two more checks make the scene volumetric where it matters:

* :meth:`CollisionScene.behind_observed` tells for query points whether they lie behind the
  observed depth (camera-occluded space: unknown, treated as occupied), except behind the
  target's own pixels;
* a box (gripper finger, palm) entirely inside a part mesh is caught by the signed
  distance of its centre to that mesh (:meth:`CollisionScene.inside_parts`).

**Penetration estimate (plausibility).** fcl gives no signed distance for BVH pairs, so the
penetration depth of a posed part is estimated from its surface samples (``model.points``,
``n_part_points`` of them):

* static: analytic. For a part whose centre lies over the bin's inner footprint the free
  space is the bin interior ``I`` (inner box, open to the top) united with everything above
  the rim; a sample's penetration is its distance to that free space, so a sample 2 cm
  below the inner floor or 2 cm into/through a wall counts 2 cm (thin walls do not cap the
  estimate at half their thickness as a plain signed distance to the wall box would).
  Otherwise: the depth inside any bin/table box, and nothing may be below the table top.
* other parts: Open3D signed distance of each part's samples to the other's mesh (both
  ways), for pairs whose bounding boxes overlap; the larger depth.
* the observed surface is *not* used: every point of a posed part projects inside its own
  rendered silhouette, whose pixels are removed from the surface, so the depth map holds no
  evidence of penetration (only of the part being too deep or too shallow, which is the
  verifier's free-space / coverage test). Without static geometry a part sunk into the
  floor is therefore caught by verification (unexplained mask -> low score), not here.

A pose is implausible when the static penetration exceeds ``tol`` or the part-part
penetration exceeds ``part_tol`` (posed neighbours carry their own pose error).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import fcl
import numpy as np
import open3d as o3d
import open3d.core as o3c
import trimesh
from scipy.spatial.transform import Rotation

from ..cell import Cell
from ..errors import InputError
from ..geometry.transforms import invert, memo_mask_box, transform_points
from ..objects.model import ObjectModel
from ..types import CameraIntrinsics, Frame
from ..types import mask_box as pixel_box
from ..render.model_crop import grid_slices, mesh_bounds, mesh_scene, render_model_crop

# --------------------------------------------------------------------------------------
# Small pure helpers
# --------------------------------------------------------------------------------------


def static_boxes_cam(cell: Cell, T_base_cam: np.ndarray) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """The cell's static boxes in the camera frame: [(name, size (3,) m, T_cam_box 4x4)]."""
    T_cam_base = invert(T_base_cam)
    out = []
    if cell.bin is not None:
        names = ["bin_floor", "bin_wall_xpos", "bin_wall_xneg", "bin_wall_ypos", "bin_wall_yneg"]
        for n, (s, T) in zip(names, cell.bin.boxes()):
            out.append((n, np.asarray(s, float), T_cam_base @ T))
    if cell.table is not None:
        s, T = cell.table.box()
        out.append(("table", np.asarray(s, float), T_cam_base @ T))
    return out


def static_meshes(cell: Cell, T_base_cam: np.ndarray) -> list[trimesh.Trimesh]:
    """The static boxes as trimesh boxes in the camera frame (for rendering test scenes)."""
    return [trimesh.creation.box(extents=s, transform=T) for _, s, T in static_boxes_cam(cell, T_base_cam)]


def box_signed_distance(points: np.ndarray, size: np.ndarray, T_ref_box: np.ndarray) -> np.ndarray:
    """Exact signed distance (m, < 0 inside) of (N, 3) points (frame ref) to a box of ``size``
    centred at ``T_ref_box``."""
    q = np.abs(transform_points(invert(T_ref_box), points)) - np.asarray(size) / 2
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    return outside + inside


def bvh_model(vertices: np.ndarray, faces: np.ndarray) -> fcl.BVHModel:
    """fcl BVH (OBBRSS) of a triangle mesh; lists are passed because python-fcl iterates them."""
    if len(faces) == 0:
        raise InputError("cannot build an fcl BVH without triangles (points-only BVHs are unsupported)")
    m = fcl.BVHModel()
    m.beginModel(len(faces), len(vertices))
    m.addSubModel(list(np.asarray(vertices, dtype=np.float64)), np.asarray(faces, dtype=np.int64).tolist())
    m.endModel()
    return m


_BVH_CACHE: dict[int, tuple[trimesh.Trimesh, fcl.BVHModel]] = {}
_STATIC_SCENE_CACHE: dict[tuple, o3d.t.geometry.RaycastingScene] = {}
_STATIC_DEPTH_CACHE: dict[tuple, np.ndarray] = {}


def _per_mesh(cache: dict, mesh: trimesh.Trimesh, build):
    """``build(mesh)`` once per mesh object: keyed by its id, with the mesh kept beside the value
    so that a recycled id is not a hit; the cache is emptied past 256 meshes."""
    hit = cache.get(id(mesh))
    if hit is not None and hit[0] is mesh:
        return hit[1]
    value = build(mesh)
    if len(cache) > 256:
        cache.clear()
    cache[id(mesh)] = (mesh, value)
    return value


def mesh_bvh(mesh: trimesh.Trimesh) -> fcl.BVHModel:
    """BVH of ``mesh`` (object frame), built once per mesh object and shared."""
    return _per_mesh(_BVH_CACHE, mesh, lambda m: bvh_model(np.asarray(m.vertices), np.asarray(m.faces)))


_HULL_CACHE: dict[int, tuple[trimesh.Trimesh, "fcl.Convex | None"]] = {}


# fcl scans every vertex of a Convex for its support point up to this many vertices, above
# it walks the edges: on the built-in parts' hulls of 192-576 vertices box-to-hull distances
# came out up to 0.2 mm longer than the box-to-mesh distance (at most 4e-8 m on those of 8
# and 10 vertices), too much for a lower bound.
HULL_MAX_VERTICES = 32


def mesh_hull(mesh: trimesh.Trimesh) -> "fcl.Convex | None":
    """fcl Convex of ``mesh``'s convex hull (object frame; its vertices are mesh vertices),
    built once per mesh and shared like ``mesh_bvh``; None when no hull can be built (a flat
    or degenerate mesh) or it has more than ``HULL_MAX_VERTICES`` vertices. Its GJK distance
    to a box (within 1e-6 m) bounds the mesh's from below: the surface lies in the hull."""
    return _per_mesh(_HULL_CACHE, mesh, _build_hull)


def _build_hull(mesh: trimesh.Trimesh) -> "fcl.Convex | None":
    try:
        h = mesh.convex_hull
        V, F = np.asarray(h.vertices, dtype=np.float64), np.asarray(h.faces, dtype=np.int64)
        return (fcl.Convex(V, len(F), np.hstack([np.full((len(F), 1), 3), F]).ravel())
                if len(F) >= 4 and 4 <= len(V) <= HULL_MAX_VERTICES else None)
    except (ValueError, RuntimeError, IndexError):  # qhull on a flat or degenerate mesh
        return None


_PLANES_CACHE: dict[int, tuple[trimesh.Trimesh, "tuple[np.ndarray, np.ndarray] | None"]] = {}


def mesh_support_planes(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray] | None:
    """Planes enclosing ``mesh`` (object frame): (unit normals (F, 3) of its convex hull's
    faces, coplanar faces once; offsets (F,) m, the largest ``n . v`` over the mesh's
    vertices), so every point x of the mesh has ``n . x <= offset``; cached per mesh like
    ``mesh_bvh``. None when no hull can be built."""
    return _per_mesh(_PLANES_CACHE, mesh, _build_planes)


def _build_planes(mesh: trimesh.Trimesh) -> "tuple[np.ndarray, np.ndarray] | None":
    try:
        N = np.unique(np.round(np.asarray(mesh.convex_hull.face_normals, dtype=np.float64), 6), axis=0)
        n = np.linalg.norm(N, axis=1, keepdims=True)
        N = N[n[:, 0] > 0.5] / n[n[:, 0] > 0.5]  # degenerate faces' zero normals left out
        return (N, (np.asarray(mesh.vertices, dtype=np.float64) @ N.T).max(axis=0)) if len(N) >= 4 else None
    except (ValueError, RuntimeError, IndexError):  # qhull on a flat or degenerate mesh
        return None


def _signed_distance_in_bounds(mesh: trimesh.Trimesh, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(indices of the object-frame points ``q`` (N, 3) within ``mesh``'s bounding box, their
    signed distances (m, float32, < 0 inside) to the mesh); the points outside the box cannot
    be inside, so only those within are ray-cast."""
    lo, hi = mesh_bounds(mesh)
    cand = np.flatnonzero(np.all((q >= lo) & (q <= hi), axis=1))
    if cand.size == 0:
        return cand, np.zeros(0, np.float32)
    return cand, mesh_scene(mesh).compute_signed_distance(o3c.Tensor(q[cand].astype(np.float32))).numpy()


def rotations_valid(R: np.ndarray) -> np.ndarray:
    """(n,) bool per rotation matrix of ``R`` (n, 3, 3): orthonormal within 1e-9 and right-handed
    (the test ``quat_wxyz`` applies to its whole batch)."""
    Rf = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    err = np.abs(np.einsum("nij,nkj->nik", Rf, Rf) - np.eye(3)).max(axis=(1, 2), initial=0.0)
    return (err < 1e-9) & (np.linalg.det(Rf) > 0)


def quat_wxyz_as(R: np.ndarray, valid: bool) -> np.ndarray:
    """(n, 4) quaternions (w, x, y, z) of (n, 3, 3) rotations, each row as ``quat_wxyz``
    gives it in a batch whose validity test came out ``valid`` (scipy converts row by row:
    a row's quaternion depends on nothing else in its batch)."""
    q = Rotation.from_matrix(np.asarray(R, dtype=np.float64).reshape(-1, 3, 3), assume_valid=bool(valid)).as_quat()
    return q[:, [3, 0, 1, 2]]


def quat_wxyz(R: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (w, x, y, z) of rotation matrices (..., 3, 3)."""
    R = np.asarray(R, dtype=np.float64)
    Rf = R.reshape(-1, 3, 3)
    # scipy orthogonalizes every matrix by an SVD first unless told they are rotations
    # (~1 ms per 150 grasps); products of rotations are, up to rounding.
    valid = bool(rotations_valid(Rf).all())
    return quat_wxyz_as(Rf, valid).reshape(R.shape[:-2] + (4,))


def quat_wxyz_each(R: np.ndarray) -> np.ndarray:
    """(n, 4) quaternions of (n, 3, 3) rotations, each as ``quat_wxyz`` of that matrix alone,
    in two scipy calls instead of n."""
    Rf = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    ok = rotations_valid(Rf)
    q = np.empty((len(Rf), 4))
    for flag in (True, False):
        rows = np.nonzero(ok == flag)[0]
        if rows.size:
            q[rows] = quat_wxyz_as(Rf[rows], flag)
    return q


_QUAT_CACHE: dict[bytes, np.ndarray] = {}


def fcl_transform(T: np.ndarray, q: np.ndarray | None = None) -> fcl.Transform:
    """fcl.Transform of a 4x4 pose. Built from a quaternion: python-fcl converts a rotation
    matrix ~10x slower (about 50 us here). ``q``: the rotation's quaternion (w, x, y, z) when
    already known (``quat_wxyz`` of it)."""
    return fcl.Transform(quat_wxyz(T[:3, :3]) if q is None else q, np.asarray(T[:3, 3], dtype=np.float64))


def fcl_transform_cached(T: np.ndarray) -> fcl.Transform:
    """``fcl_transform(T)`` with the quaternion remembered by the matrix's bytes (the cell's
    static boxes: the same poses frame after frame)."""
    R = np.ascontiguousarray(T[:3, :3], dtype=np.float64)
    key = R.tobytes()
    q = _QUAT_CACHE.get(key)
    if q is None:
        if len(_QUAT_CACHE) > 256:
            _QUAT_CACHE.clear()
        q = _QUAT_CACHE[key] = quat_wxyz(R)
    return fcl_transform(T, q)


class FclPool:
    """fcl collision objects reused from call to call. python-fcl releases a CollisionObject
    with ``free()`` instead of its destructor, so the shared_ptr control block of its geometry
    (~31 bytes) is never returned: creating thousands per frame (gripper boxes of every
    grasp) makes a long-running process grow without bound. Objects taken from a pool are
    re-posed (``setTransform``, which also updates their AABB) instead of created.

    ``reset()`` hands every object out again, so whatever was taken before must no longer be
    in use: one pool per owner (a GraspFilter; a Pipeline runs in one thread at a time)."""

    def __init__(self) -> None:
        self._objs: dict[tuple, list[tuple[object, fcl.CollisionObject]]] = {}
        self._next: dict[tuple, int] = {}
        self._pinned: dict[int, object] = {}  # meshes whose id is in a key: never reused while pooled

    def reset(self) -> None:
        self._next.clear()

    def take(self, key: tuple, make_geom, tf: fcl.Transform) -> tuple[object, fcl.CollisionObject]:
        """(geometry, object) of kind ``key`` posed at ``tf``; ``make_geom()`` builds the
        geometry when the pool has no free object of that kind."""
        objs = self._objs.setdefault(key, [])
        k = self._next.get(key, 0)
        if k == len(objs):
            g = make_geom()
            objs.append((g, fcl.CollisionObject(g, tf)))
        else:
            objs[k][1].setTransform(tf)
        self._next[key] = k + 1
        return objs[k]

    def box(self, size, tf: fcl.Transform) -> tuple[fcl.Box, fcl.CollisionObject]:
        size = tuple(float(x) for x in size)
        return self.take(("box",) + size, lambda: fcl.Box(*size), tf)

    def mesh(self, mesh: trimesh.Trimesh, tf: fcl.Transform) -> tuple[fcl.BVHModel, fcl.CollisionObject]:
        self._pinned[id(mesh)] = mesh
        return self.take(("mesh", id(mesh)), lambda: mesh_bvh(mesh), tf)

    def hull(self, mesh: trimesh.Trimesh, tf: fcl.Transform) -> tuple["fcl.Convex", fcl.CollisionObject]:
        """(``mesh_hull(mesh)``, its object at ``tf``); the mesh must have a hull."""
        self._pinned[id(mesh)] = mesh
        return self.take(("hull", id(mesh)), lambda: mesh_hull(mesh), tf)


def box_object(size, tf: fcl.Transform, pool: FclPool | None = None) -> tuple[fcl.Box, fcl.CollisionObject]:
    """(fcl.Box of ``size`` (3,) m, its object at ``tf``): from ``pool`` when given, else new."""
    if pool is not None:
        return pool.box(size, tf)
    g = fcl.Box(*size)
    return g, fcl.CollisionObject(g, tf)

def grid_surface_mesh(depth: np.ndarray, K: CameraIntrinsics, keep: np.ndarray, stride: int,
                      jump_abs_m: float = 0.01, jump_rel: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate the depth map on a grid of every ``stride``-th pixel.

    ``keep``: (H, W) bool pixels allowed in the mesh (depth > 0 is also required). Returns
    vertices (V, 3) camera frame (m) and faces (F, 3) int64; a quad becomes two triangles
    when its 4 corners are kept and their depth range is below
    ``max(jump_abs_m, jump_rel * z * stride / fx)`` (no triangles across discontinuities).
    """
    H, W = depth.shape
    s = max(1, int(stride))
    vs = np.arange(s // 2, H, s)
    us = np.arange(s // 2, W, s)
    z = depth[np.ix_(vs, us)].astype(np.float64)
    ok = keep[np.ix_(vs, us)] & (z > 0)
    gh, gw = z.shape
    if gh < 2 or gw < 2:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    c = [z[:-1, :-1], z[:-1, 1:], z[1:, :-1], z[1:, 1:]]
    o = [ok[:-1, :-1], ok[:-1, 1:], ok[1:, :-1], ok[1:, 1:]]
    zmax = np.maximum.reduce(c)
    zmin = np.minimum.reduce(c)
    thr = np.maximum(jump_abs_m, jump_rel * zmax * s / K.fx)
    quad = o[0] & o[1] & o[2] & o[3] & (zmax - zmin <= thr)
    qi, qj = np.nonzero(quad)
    if qi.size == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    idx = np.arange(gh * gw).reshape(gh, gw)
    a, b = idx[qi, qj], idx[qi, qj + 1]
    cc, d = idx[qi + 1, qj], idx[qi + 1, qj + 1]
    F = np.concatenate([np.stack([a, cc, b], 1), np.stack([b, cc, d], 1)])
    used, inv = np.unique(F.ravel(), return_inverse=True)
    F = inv.reshape(-1, 3).astype(np.int64)
    gv, gu = np.divmod(used, gw)
    zz = z[gv, gu]
    uu = us[gu].astype(np.float64)
    vv = vs[gv].astype(np.float64)
    V = np.stack([(uu - K.cx) * zz / K.fx, (vv - K.cy) * zz / K.fy, zz], axis=1)
    return V, F


def _stamp_silhouette(own: np.ndarray, R: np.ndarray, box: tuple[int, int, int, int], stride: int
                      ) -> tuple[int, int, int, int] | None:
    """Set the pixels of ``own`` (H, W) bool where the render ``R`` of ``box`` (on the
    ``stride`` grid, see ``render_model_crop``) hits: with a stride, each hit sample's
    stride x stride block centred on it. Returns the (u0, v0, u1, v1) box of the pixels it
    may have set (clipped to the image; None when none)."""
    H, W = own.shape
    if stride == 1:
        u0, v0, u1, v1 = box
        own[v0:v1, u0:u1] |= R > 0
        u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, W), min(v1, H)
        return (u0, v0, u1, v1) if u1 > u0 and v1 > v0 else None
    rows, cols = grid_slices(box, stride)
    blocks = np.repeat(np.repeat(R > 0, stride, axis=0), stride, axis=1)
    v0, u0 = rows.start - stride // 2, cols.start - stride // 2  # the first block's corner
    a, b = max(0, -v0), max(0, -u0)
    v1, u1 = min(H, v0 + blocks.shape[0]), min(W, u0 + blocks.shape[1])
    if v1 > v0 + a and u1 > u0 + b:
        own[v0 + a:v1, u0 + b:u1] |= blocks[a:v1 - v0, b:u1 - u0]
        return (u0 + b, v0 + a, u1, v1)
    return None


# The last stride ``surface_stride`` confirmed per c: a fixed camera over the same bin gives the
# same stride frame after frame, and a confirmed candidate is exact whatever it came from.
_LAST_STRIDE: dict[float, int] = {}


def surface_stride(depth: np.ndarray, c: float) -> int | None:
    """``max(1, round(c / median))`` of the valid (> 0) pixels of ``depth`` (H, W) m, exactly
    as ``np.median`` gives it (None without valid pixels), where c = spacing (m) x fx (px).

    The stride changes only where the median crosses ``c / (s +- 0.5)``: a candidate is
    confirmed by counting the pixels on either side of that interval (a few comparisons over
    the frame instead of a selection of all its depths). Candidates: the last stride confirmed
    for this c, then the one from the median of a 1/16 subsample; when the counts confirm
    neither, the full median decides."""
    valid = depth > 0
    n = int(np.count_nonzero(valid))
    if n == 0:
        return None
    lo_idx, hi_idx = (n - 1) // 2, n // 2        # the middle order statistics

    def confirmed(s: int) -> bool:
        # the interval of medians rounding to s, shrunk by 1e-6 (relative): far wider than
        # the float32 mean of the two middle depths and the float64 division
        lo = c / (s + 0.5) * (1 + 1e-6)
        hi = np.inf if s == 1 else c / (s - 0.5) * (1 - 1e-6)
        return (int(np.count_nonzero(valid & (depth <= lo))) <= lo_idx
                and int(np.count_nonzero(valid & (depth < hi))) >= hi_idx + 1)

    if c > 0:
        last = _LAST_STRIDE.get(c)
        if last is not None and confirmed(last):
            return last
        sub = depth[::4, ::4]
        sub = sub[sub > 0]
        if sub.size:
            s = max(1, int(round(c / float(np.median(sub)))))
            if s != last and confirmed(s):
                if len(_LAST_STRIDE) > 64:
                    _LAST_STRIDE.clear()
                _LAST_STRIDE[c] = s
                return s
    return max(1, int(round(c / float(np.median(depth[valid])))))


def _flat(a: np.ndarray) -> np.ndarray:
    """``a`` as a flat view (a copy only when it is not contiguous): pixel (v, u) of an
    (H, W) image is element v * W + u."""
    return a.reshape(-1)


def _dilate(mask: np.ndarray, px: int) -> np.ndarray:
    """``mask`` (H, W) bool dilated by a (2 px + 1)^2 square. Only the window of its True
    pixels' box grown by ``px`` can change (beyond it every neighbour is False, like the
    image border, which dilation ignores): the same pixels as dilating the whole image."""
    if px <= 0:
        return mask
    u0, v0, u1, v1 = pixel_box(mask)
    if u1 == 0:
        return mask
    H, W = mask.shape
    win = (slice(max(v0 - px, 0), min(v1 + px, H)), slice(max(u0 - px, 0), min(u1 + px, W)))
    out = np.zeros((H, W), bool)
    k = np.ones((2 * px + 1, 2 * px + 1), np.uint8)
    out[win] = cv2.dilate(mask[win].astype(np.uint8), k).astype(bool)
    return out


def _dilate_within(mask: np.ndarray, boxes: list[tuple[int, int, int, int]], px: int) -> tuple[slice, slice] | None:
    """``mask`` (H, W) bool dilated as ``_dilate(mask, px)`` does, in place, given ``boxes``
    (u0, v0, u1, v1) that hold all its True pixels: any window holding their box grown by
    ``px`` gives the same pixels (every neighbour outside it is False), so no scan of the
    image is needed. Returns the window (rows, columns; None when ``boxes`` is empty)."""
    if not boxes:
        return None
    H, W = mask.shape
    p = max(int(px), 0)
    win = (slice(max(min(b[1] for b in boxes) - p, 0), min(max(b[3] for b in boxes) + p, H)),
           slice(max(min(b[0] for b in boxes) - p, 0), min(max(b[2] for b in boxes) + p, W)))
    if p > 0:
        k = np.ones((2 * p + 1, 2 * p + 1), np.uint8)
        mask[win] = cv2.dilate(mask[win].astype(np.uint8), k).astype(bool)
    return win


# --------------------------------------------------------------------------------------
# Scene
# --------------------------------------------------------------------------------------


@dataclass
class ScenePart:
    """A posed part in the scene. ``name`` must be unique in the scene (e.g. "hex_nut#3");
    ``mask``: (H, W) bool observed pixels of this part (optional; its rendered silhouette is
    removed from the observed surface too)."""

    name: str
    model: ObjectModel
    T_cam_obj: np.ndarray
    mask: np.ndarray | None = None


@dataclass
class Plausibility:
    """Penetration estimate of one posed part (metres, >= 0; see module doc)."""

    plausible: bool
    penetration_m: float
    static_m: float = 0.0
    parts_m: float = 0.0
    worst: str = ""          # what it penetrates most ("static", a part name, "")
    notes: list[str] = field(default_factory=list)


class CollisionScene:
    """fcl scene of a frame: static cell geometry + observed surface + posed parts.

    Poses and points in and out are in the camera frame; the fcl objects themselves are in
    ``world`` = base frame when ``T_base_cam`` is known, else the camera frame
    (``T_world_cam``): query objects must be placed with ``T_world_cam @ T_cam_x``.

    Args:
        cell: the cell (None: no static geometry).
        parts: posed parts (targets and neighbours).
        frame: the observation (None: no observed surface, no occupancy test: an "exact"
            scene from meshes alone, e.g. ground truth).
        T_base_cam: hand-eye pose; default ``frame.T_base_cam`` then ``cell.T_base_cam``.
        surface_spacing_m: grid spacing of the surface mesh at the median depth (sets the
            stride unless ``surface_stride`` is given).
        mask_dilate_px: dilation of part pixels removed from the surface / the occupancy test.
        static_explain_tol_m: observed pixels this close to the ray-cast static geometry are
            represented by the static boxes, not the surface mesh.
        static_explain_noise_k, static_explain_max_m: ... or this many sigmas of the observed
            static surface's depth noise where that is larger, at most static_explain_max_m (m).
        occupancy_tol_m: a point counts as behind the observed surface when deeper than
            ``max(occupancy_tol_m, 3 sigma_1m z^2)``.
        n_part_points: surface samples per part for the penetration estimate.
        pool: an FclPool the static and part objects are taken from (None: new objects);
            the scene is then valid until the pool's next ``reset()``.
        render_stride: the parts' silhouettes (removed from the surface) are ray-cast on the
            pixels whose row and column are multiples of this, each sample standing for its
            stride x stride block (before the ``mask_dilate_px`` dilation); 1 = every pixel.
            The same stride as the verifier's ``ray_stride`` reuses its renders.
    """

    def __init__(self, cell: Cell | None, parts: list[ScenePart], frame: Frame | None = None, *,
                 T_base_cam: np.ndarray | None = None, surface_spacing_m: float = 0.006,
                 surface_stride: int | None = None, mask_dilate_px: int = 2,
                 static_explain_tol_m: float = 0.006, jump_abs_m: float = 0.01, jump_rel: float = 3.0,
                 occupancy_tol_m: float = 0.006, sigma_1m: float = 0.0015, n_part_points: int = 400,
                 pool: FclPool | None = None, render_stride: int = 1, static_explain_noise_k: float = 3.0,
                 static_explain_max_m: float = 0.03) -> None:
        names = [p.name for p in parts]
        if len(set(names)) != len(names):
            raise InputError(f"scene part names must be unique, got {names}")
        self.cell = cell
        self.frame = frame
        self.notes: list[str] = []
        if T_base_cam is None and frame is not None:
            T_base_cam = frame.T_base_cam
        if T_base_cam is None and cell is not None:
            T_base_cam = cell.T_base_cam
        self.T_base_cam = None if T_base_cam is None else np.asarray(T_base_cam, dtype=np.float64)
        # fcl objects live in the base frame when known: the bin and table boxes are then
        # axis-aligned, so their AABBs are tight and the broad phase passes far fewer pairs.
        self.T_world_cam = np.eye(4) if self.T_base_cam is None else self.T_base_cam
        self.parts: dict[str, ScenePart] = {p.name: p for p in parts}
        self.mask_dilate_px = int(mask_dilate_px)
        self.occupancy_tol_m = float(occupancy_tol_m)
        self.sigma_1m = float(sigma_1m)
        self.n_part_points = int(n_part_points)
        self.jump_abs_m, self.jump_rel = float(jump_abs_m), float(jump_rel)
        self.static_explain_tol_m = float(static_explain_tol_m)
        if not (static_explain_noise_k >= 0 and static_explain_max_m >= static_explain_tol_m):
            raise InputError(f"static_explain_noise_k must be >= 0 and static_explain_max_m >= static_explain_tol_m "
                             f"({static_explain_tol_m} m); got {static_explain_noise_k}, {static_explain_max_m} m")
        self.static_explain_noise_k = float(static_explain_noise_k)
        self.static_explain_max_m = float(static_explain_max_m)
        self.static_explain_used_m = self.static_explain_tol_m  # after the surface is built: the tolerance taken
        if int(render_stride) < 1:
            raise InputError(f"render_stride must be an integer >= 1 (pixels), got {render_stride}")
        self.render_stride = int(render_stride)

        # names of fcl geometries (contacts report geometries, not objects)
        self.geom_names: dict[int, str] = {}
        self._keep: list = []   # keep python geometries alive while ids are in geom_names

        # static boxes
        self.static: list[tuple[str, np.ndarray, np.ndarray]] = []
        if cell is not None and self.T_base_cam is not None:
            self.static = static_boxes_cam(cell, self.T_base_cam)
        elif cell is not None:
            self.notes.append("no T_base_cam: static cell geometry (bin, table) skipped")
        self.static_objs: list[fcl.CollisionObject] = []
        self.pool = pool
        for n, s, T in self.static:
            g, o = box_object(s, fcl_transform_cached(self.T_world_cam @ T), pool)
            self._name(g, "static:" + n)
            self.static_objs.append(o)

        # posed parts
        self.part_objs: dict[str, fcl.CollisionObject] = {}
        self._part_tf: dict[str, fcl.Transform] = {}
        self._hull_objs: dict[str, fcl.CollisionObject | None] = {}
        self._planes: dict[str, tuple[np.ndarray, np.ndarray] | None] = {}
        T_world_parts = [self.T_world_cam @ p.T_cam_obj for p in parts]
        q_parts = quat_wxyz_each(np.reshape([T[:3, :3] for T in T_world_parts], (-1, 3, 3)))
        for p, T, q in zip(parts, T_world_parts, q_parts):
            tf = fcl_transform(T, q)
            self._part_tf[p.name] = tf
            if pool is not None:
                g, self.part_objs[p.name] = pool.mesh(p.model.mesh, tf)
            else:
                g = mesh_bvh(p.model.mesh)
                self.part_objs[p.name] = fcl.CollisionObject(g, tf)
            self.geom_names.setdefault(id(g), "part:" + p.model.name)

        # observed surface
        self.surface_obj: fcl.CollisionObject | None = None
        self.surface_triangles = 0
        self.own_pixels: dict[str, np.ndarray] = {}
        self.removed_pixels: np.ndarray | None = None  # (H, W) posed parts' pixels (dilated), not in the surface
        if frame is not None and frame.depth is not None:
            self._build_surface(frame, surface_spacing_m, surface_stride)
        self._managers: dict[str | None, fcl.DynamicAABBTreeCollisionManager] = {}
        self._points: dict[str, np.ndarray] = {}
        self._points_lohi: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._pair_depths: dict[tuple[str, str], float] = {}
        self._inv: dict[str, np.ndarray] = {}
        self._T_bin_cam: np.ndarray | None = None
        self._bounds: tuple[list[fcl.CollisionObject], list[str | None], np.ndarray, np.ndarray] | None = None

    def _name(self, geom, name: str) -> None:
        self.geom_names[id(geom)] = name
        self._keep.append(geom)

    # -- observed surface ------------------------------------------------------------------
    def _build_surface(self, frame: Frame, spacing_m: float, stride: int | None) -> None:
        D, K = frame.depth, frame.intrinsics
        H, W = D.shape
        removed = np.zeros((H, W), bool)
        for p in self.parts.values():
            # each part's pixels are set, dilated and removed within the window of its mask's
            # and silhouette's boxes (full-image passes cost ~0.1 ms each)
            own = np.zeros((H, W), bool)
            boxes = []
            if p.mask is not None:
                if p.mask.shape != (H, W):
                    raise InputError(f"part {p.name}: mask is {p.mask.shape}, depth is {(H, W)}")
                u0, v0, u1, v1 = memo_mask_box(p.mask)
                if u1 > u0:
                    own[v0:v1, u0:u1] = p.mask[v0:v1, u0:u1]
                    boxes.append((u0, v0, u1, v1))
            r = render_model_crop(p.model.mesh, p.T_cam_obj, K, stride=self.render_stride)
            if r is not None:
                b = _stamp_silhouette(own, *r, self.render_stride)
                if b is not None:
                    boxes.append(b)
            win = _dilate_within(own, boxes, self.mask_dilate_px)
            self.own_pixels[p.name] = own
            if win is not None:
                removed[win] |= own[win]
        self.removed_pixels = removed
        if stride is None:
            stride = surface_stride(D, spacing_m * K.fx)
            if stride is None:
                self.notes.append("depth has no valid pixels: no observed surface")
                return
        elif not (D > 0).any():
            self.notes.append("depth has no valid pixels: no observed surface")
            return
        self.surface_stride = int(stride)
        keep = ~removed
        if self.static:
            # Static depth only at the grid pixels the surface mesh samples (1/stride^2 of the rays).
            s = self.surface_stride
            vs, us = np.arange(s // 2, H, s), np.arange(s // 2, W, s)
            uu, vv = np.meshgrid(us, vs)
            Sg = self._static_depth_grid(uu, vv, H, W, s)
            Dg = D[np.ix_(vs, us)]
            kept = keep[np.ix_(vs, us)]
            tol = self.static_explain_used_m = self._explain_tol(Dg, Sg, kept)
            explained = (Sg > 0) & (np.abs(Dg - Sg) <= tol)
            # observed points *behind* the static surface are mixed/noisy pixels: drop them too
            behind = (Sg > 0) & (Dg > Sg + tol)
            sub = kept & ~explained & ~behind
            keep = np.zeros_like(keep)
            keep[np.ix_(vs, us)] = sub
        V, F = grid_surface_mesh(D, K, keep, stride, self.jump_abs_m, self.jump_rel)
        self.surface_triangles = int(len(F))
        if len(F) == 0:
            return
        Vw = transform_points(self.T_world_cam, V)
        g = bvh_model(Vw, F)
        self._name(g, "surface")
        self.surface_obj = fcl.CollisionObject(g, fcl.Transform())
        self._surface_bounds = (Vw.min(axis=0), Vw.max(axis=0))

    def _explain_tol(self, Dg: np.ndarray, Sg: np.ndarray, kept: np.ndarray) -> float:
        """Tolerance (m) within which observed depth counts as the static geometry:
        ``static_explain_tol_m``, or ``static_explain_noise_k`` x the spread of the observed
        floor and walls about the ray-cast boxes where that is larger (1.4826 x the median
        absolute residual of the kept grid pixels within 3 cm of them, >= 50 of them), at most
        ``static_explain_max_m``. A noisy sensor's floor would otherwise stay in the surface
        mesh as spikes of several sigma, on which every low grasp collides."""
        tol = self.static_explain_tol_m
        if self.static_explain_noise_k <= 0:
            return tol
        r = np.abs(Dg - Sg)[kept & (Sg > 0) & (Dg > 0)]
        r = r[r <= 0.03]
        if r.size < 50:
            return tol
        return float(min(max(tol, self.static_explain_noise_k * 1.4826 * float(np.median(r))),
                         self.static_explain_max_m))

    def _static_scene(self) -> o3d.t.geometry.RaycastingScene:
        """RaycastingScene of the static boxes in the camera frame (cached per geometry)."""
        key = self._static_key()
        sc = _STATIC_SCENE_CACHE.get(key)
        if sc is None:
            sc = o3d.t.geometry.RaycastingScene()
            for m in static_meshes(self.cell, self.T_base_cam):  # type: ignore[arg-type]
                sc.add_triangles(o3c.Tensor(np.asarray(m.vertices, np.float32)),
                                 o3c.Tensor(np.asarray(m.faces, np.uint32)))
            if len(_STATIC_SCENE_CACHE) > 8:
                _STATIC_SCENE_CACHE.clear()
            _STATIC_SCENE_CACHE[key] = sc
        return sc

    def _static_key(self) -> tuple:
        return tuple((n, tuple(np.round(s, 9)), tuple(np.round(T, 9).ravel())) for n, s, T in self.static)

    def _static_depth_grid(self, uu: np.ndarray, vv: np.ndarray, H: int, W: int, s: int) -> np.ndarray:
        """``static_depth_at(uu, vv)`` on the surface grid of stride ``s`` of an (H, W) image,
        remembered per static geometry, intrinsics and grid (the cell does not move between
        frames; read-only)."""
        K = self.frame.intrinsics  # type: ignore[union-attr]
        key = (self._static_key(), K.fx, K.fy, K.cx, K.cy, K.width, K.height, H, W, s)
        d = _STATIC_DEPTH_CACHE.get(key)
        if d is None:
            d = self.static_depth_at(uu, vv)
            d.flags.writeable = False
            if len(_STATIC_DEPTH_CACHE) > 8:
                _STATIC_DEPTH_CACHE.clear()
            _STATIC_DEPTH_CACHE[key] = d
        return d

    def static_depth_at(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Ray-cast depth (camera z, m; 0 = no hit) of the static boxes at pixels (u, v) (any shape)."""
        if not self.static or self.frame is None:
            return np.zeros(np.shape(u), np.float32)
        K = self.frame.intrinsics
        u = np.asarray(u, np.float32)
        v = np.asarray(v, np.float32)
        rays = np.zeros(u.shape + (6,), np.float32)
        rays[..., 3] = (u - K.cx) / K.fx
        rays[..., 4] = (v - K.cy) / K.fy
        rays[..., 5] = 1.0
        t = self._static_scene().cast_rays(o3c.Tensor(rays))["t_hit"].numpy()
        return np.where(np.isfinite(t), t, 0.0).astype(np.float32)

    # -- managers ----------------------------------------------------------------------------
    def manager(self, exclude: str | None = None) -> fcl.DynamicAABBTreeCollisionManager:
        """Broad-phase manager over static + surface + parts except ``exclude`` (cached)."""
        m = self._managers.get(exclude)
        if m is None:
            objs = list(self.static_objs)
            if self.surface_obj is not None:
                objs.append(self.surface_obj)
            objs += [o for n, o in self.part_objs.items() if n != exclude]
            m = fcl.DynamicAABBTreeCollisionManager()
            if objs:
                m.registerObjects(objs)
            m.setup()
            self._managers[exclude] = m
        return m

    def hull_obj(self, name: str) -> fcl.CollisionObject | None:
        """fcl object of the convex hull of part ``name``'s mesh at its pose (see ``mesh_hull``;
        made on first use, from the scene's pool when it has one); None without a hull."""
        if name in self._hull_objs:
            return self._hull_objs[name]
        mesh, tf = self.parts[name].model.mesh, self._part_tf[name]
        hull = mesh_hull(mesh)
        o = None
        if hull is not None:
            o = self.pool.hull(mesh, tf)[1] if self.pool is not None else fcl.CollisionObject(hull, tf)
        self._hull_objs[name] = o
        return o

    def support_planes(self, name: str) -> tuple[np.ndarray, np.ndarray] | None:
        """``mesh_support_planes`` of part ``name`` in the world frame (normals (F, 3), offsets
        (F,) m), once per scene; None without them."""
        if name in self._planes:
            return self._planes[name]
        pl = mesh_support_planes(self.parts[name].model.mesh)
        if pl is not None:
            T = self.T_world_cam @ self.parts[name].T_cam_obj
            N = pl[0] @ T[:3, :3].T
            pl = (N, pl[1] + N @ T[:3, 3])
        self._planes[name] = pl
        return pl

    def world_bounds(self, exclude: str | None = None
                     ) -> tuple[list[fcl.CollisionObject], np.ndarray, np.ndarray]:
        """The objects of ``manager(exclude)`` (static boxes, surface, parts but ``exclude``)
        with their tight axis-aligned bounds in the world frame: (objects, lo (M, 3), hi (M, 3)) m.
        Vectorised broad phases test these instead of calling back into Python per pair."""
        self._build_bounds()
        objs, owner, lo, hi = self._bounds  # type: ignore[misc]
        keep = self._keep_rows(exclude)
        return [objs[k] for k in keep], lo[keep], hi[keep]

    def world_obbs(self, exclude: str | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Oriented bounding boxes of the objects of ``world_bounds(exclude)``, in its order:
        (centres (M, 3) m, rotations (M, 3, 3) world <- box, half sizes (M, 3) m, exact (M,)
        bool: the object is this box itself, an fcl Box). Static boxes are themselves, a part
        is the bounding box of its mesh in the object frame, the surface its world bounds."""
        self._build_bounds()
        c, R, h, exact = self._obbs  # type: ignore[misc]
        keep = self._keep_rows(exclude)
        return c[keep], R[keep], h[keep], exact[keep]

    def world_owners(self) -> list[str | None]:
        """The part owning each object of ``world_bounds()`` (None: static box or surface)."""
        self._build_bounds()
        return list(self._bounds[1])  # type: ignore[index]

    def _keep_rows(self, exclude: str | None) -> list[int]:
        owner = self._bounds[1]  # type: ignore[index]
        return [k for k, n in enumerate(owner) if n is None or n != exclude]

    def _build_bounds(self) -> None:
        if self._bounds is not None:
            return
        objs, owner, lo, hi = [], [], [], []
        oc, oR, oh, exact = [], [], [], []
        for (_, s, T), o in zip(self.static, self.static_objs):
            Tw = self.T_world_cam @ T
            h = np.abs(Tw[:3, :3]) @ (np.asarray(s, float) / 2)
            objs.append(o), owner.append(None), lo.append(Tw[:3, 3] - h), hi.append(Tw[:3, 3] + h)
            oc.append(Tw[:3, 3]), oR.append(Tw[:3, :3]), oh.append(np.asarray(s, float) / 2), exact.append(True)
        if self.surface_obj is not None:
            objs.append(self.surface_obj), owner.append(None)
            lo.append(self._surface_bounds[0]), hi.append(self._surface_bounds[1])
            oc.append((self._surface_bounds[0] + self._surface_bounds[1]) / 2), oR.append(np.eye(3))
            oh.append((self._surface_bounds[1] - self._surface_bounds[0]) / 2), exact.append(False)
        for n, o in self.part_objs.items():
            p = self.parts[n]
            Tw = self.T_world_cam @ p.T_cam_obj
            V = transform_points(Tw, np.asarray(p.model.mesh.vertices))
            objs.append(o), owner.append(n), lo.append(V.min(axis=0)), hi.append(V.max(axis=0))
            b_lo, b_hi = mesh_bounds(p.model.mesh)
            oc.append(Tw[:3, :3] @ ((b_lo + b_hi) / 2) + Tw[:3, 3]), oR.append(Tw[:3, :3])
            oh.append((b_hi - b_lo) / 2), exact.append(False)
        self._bounds = (objs, owner, np.reshape(lo, (-1, 3)), np.reshape(hi, (-1, 3)))
        self._obbs = (np.reshape(oc, (-1, 3)), np.reshape(oR, (-1, 3, 3)), np.reshape(oh, (-1, 3)),
                      np.asarray(exact, bool))

    def part_points(self, name: str) -> np.ndarray:
        """(n_part_points, 3) surface samples of part ``name`` in the camera frame."""
        P = self._points.get(name)
        if P is None:
            p = self.parts[name]
            pts = p.model.points if len(p.model.points) else np.asarray(p.model.mesh.vertices)
            step = max(1, len(pts) // max(1, self.n_part_points))
            P = transform_points(p.T_cam_obj, pts[::step])
            self._points[name] = P
        return P

    def _points_bounds(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(lo (3,), hi (3,)) of ``part_points(name)``, once per scene."""
        b = self._points_lohi.get(name)
        if b is None:
            P = self.part_points(name)
            b = self._points_lohi[name] = (P.min(0), P.max(0))
        return b

    # -- queries -----------------------------------------------------------------------------
    def noise_tol(self, z: np.ndarray) -> np.ndarray:
        return np.maximum(self.occupancy_tol_m, 3.0 * self.sigma_1m * np.asarray(z, float) ** 2)

    def behind_observed(self, points: np.ndarray, exclude: str | None = None) -> np.ndarray:
        """Depth (m) by which camera-frame ``points`` (..., 3) lie behind the observed surface,
        minus the noise tolerance (> 0 = in camera-occluded space); 0 outside the image, at
        missing depth and behind ``exclude``'s own pixels. All zeros without an observation."""
        return self.behind_observed_rows(points[None], [exclude])[0]

    def behind_observed_rows(self, points: np.ndarray, excludes: list[str | None]) -> np.ndarray:
        """``behind_observed(points[i], excludes[i])`` for each row i of ``points`` (n, P, 3),
        in one pass: (n, P) m."""
        shp = points.shape[:-1]
        if self.frame is None or self.frame.depth is None:
            return np.zeros(shp)
        P = points.reshape(-1, 3)
        z = P[:, 2]
        i, d = self._behind_candidates(P, shp, excludes)
        b = np.zeros(P.shape[0])
        b[i] = z[i] - d - self.noise_tol(d)
        return np.maximum(b, 0.0).reshape(shp)

    def count_behind_rows(self, points: np.ndarray, excludes: list[str | None]) -> np.ndarray:
        """(n,) int: per row i of ``points`` (n, P, 3), how many of its points
        ``behind_observed_rows`` puts behind the observed surface (> 0), without the (n, P)
        depths."""
        n = points.shape[0]
        if self.frame is None or self.frame.depth is None or points.size == 0:
            return np.zeros(n, np.int64)
        P = points.reshape(-1, 3)
        i, d = self._behind_candidates(P, points.shape[:-1], excludes)
        behind = i[P[i, 2] - d - self.noise_tol(d) > 0]
        return np.bincount(behind // points.shape[1], minlength=n)

    def _behind_candidates(self, P: np.ndarray, shp: tuple, excludes: list[str | None]
                           ) -> tuple[np.ndarray, np.ndarray]:
        """(flat indices into ``P`` (N, 3) of the points that project into the image onto a
        valid depth not behind their row's excluded part's own pixels, ascending; those
        depths (float64) m). ``shp``: (n, ...) the rows' shape, ``excludes`` per row."""
        D, K = self.frame.depth, self.frame.intrinsics  # type: ignore[union-attr]
        H, W = D.shape
        z = P[:, 2]
        front = z > 1e-6
        zs = np.where(front, z, 1.0)
        u = np.round(K.fx * P[:, 0] / zs + K.cx).astype(np.int64)
        v = np.round(K.fy * P[:, 1] / zs + K.cy).astype(np.int64)
        # the points projecting into the image, compressed once (ascending): every later step
        # (depth, own pixels, the depth test) works on them alone, by flat pixel index
        inside = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        i = np.flatnonzero(inside)
        lin = v * W + u if i.size == len(P) else v[i] * W + u[i]  # all inside: no gathers
        d = _flat(D)[lin].astype(np.float64)
        keep = d > 0
        per_row = int(np.prod(shp[1:], dtype=int))
        if per_row > 0:
            # rows excluding the same part come in runs (a part's grasps are consecutive): the
            # run's points are one slice of the compressed points
            r0 = 0
            for r1 in range(1, len(excludes) + 1):
                if r1 < len(excludes) and excludes[r1] == excludes[r0]:
                    continue
                own = self.own_pixels.get(excludes[r0]) if excludes[r0] is not None else None
                if own is not None:
                    a, b = np.searchsorted(i, (r0 * per_row, r1 * per_row))
                    if b > a:
                        keep[a:b] &= ~_flat(own)[lin[a:b]]
                r0 = r1
        return i[keep], d[keep]

    def inside_parts(self, points: np.ndarray, exclude: str | None = None) -> np.ndarray:
        """(N,) bool: camera-frame points lying inside a posed part's mesh (signed distance < 0),
        skipping part ``exclude``. Catches boxes fully inside a mesh, which fcl's BVH misses."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        hit = np.zeros(len(points), bool)
        for n, p in self.parts.items():
            if n == exclude:
                continue
            cand, sd = _signed_distance_in_bounds(p.model.mesh, transform_points(self._T_obj_cam(n), points))
            hit[cand[sd < 0]] = True
        return hit

    def static_penetration(self, points_cam: np.ndarray, centre_cam: np.ndarray) -> float:
        """Largest penetration (m) of camera-frame points into the static geometry (see module doc)."""
        if self.T_base_cam is None or self.cell is None or not self.static:
            return 0.0
        Pb = transform_points(self.T_base_cam, points_cam)
        pen = 0.0
        if self.cell.table is not None:
            pen = max(pen, float(np.max(self.cell.table.height - Pb[:, 2])))
        b = self.cell.bin
        if b is not None:
            if self._T_bin_cam is None:  # once per scene
                self._T_bin_cam = invert(b.T_base_bin) @ self.T_base_cam
            T_bin_cam = self._T_bin_cam
            P = transform_points(T_bin_cam, points_cam)
            c = transform_points(T_bin_cam, centre_cam[None])[0]
            L, Wd, Hh = b.inner_size
            if abs(c[0]) < L / 2 and abs(c[1]) < Wd / 2:
                dx = np.maximum(np.abs(P[:, 0]) - L / 2, 0.0)
                dy = np.maximum(np.abs(P[:, 1]) - Wd / 2, 0.0)
                dz = np.maximum(b.floor - P[:, 2], 0.0)
                d_int = np.sqrt(dx ** 2 + dy ** 2 + dz ** 2)
                d_above = np.maximum(b.floor + Hh - P[:, 2], 0.0)
                pen = max(pen, float(np.max(np.minimum(d_int, d_above))))
            else:
                for n, s, T in self.static:
                    if n.startswith("bin"):
                        pen = max(pen, float(np.max(-box_signed_distance(points_cam, s, T))))
        return max(pen, 0.0)

    def part_penetration(self, name: str) -> tuple[float, str]:
        """Largest mutual penetration (m) of part ``name`` with any other posed part, and which."""
        p = self.parts[name]
        A = self.part_points(name)
        lo_a, hi_a = self._points_bounds(name)
        best, who = 0.0, ""
        for n, q in self.parts.items():
            if n == name:
                continue
            B = self.part_points(n)
            lo_b, hi_b = self._points_bounds(n)
            if (lo_b > hi_a).any() or (hi_b < lo_a).any():
                continue
            d1 = self._pair_depth(name, n, A, q)
            d2 = self._pair_depth(n, name, B, p)
            d = max(d1, d2)
            if d > best:
                best, who = d, n
        return best, who

    def _pair_depth(self, of: str, into: str, points_cam: np.ndarray, part: ScenePart) -> float:
        """``_depth_inside`` of part ``of``'s samples in part ``into``, once per scene (the
        plausibility of either part of a pair asks for both directions)."""
        key = (of, into)
        d = self._pair_depths.get(key)
        if d is None:
            d = self._pair_depths[key] = self._depth_inside(points_cam, part, self._T_obj_cam(into))
        return d

    def _T_obj_cam(self, name: str) -> np.ndarray:
        """``invert(T_cam_obj)`` of part ``name``, once per scene."""
        T = self._inv.get(name)
        if T is None:
            T = self._inv[name] = invert(self.parts[name].T_cam_obj)
        return T

    @staticmethod
    def _depth_inside(points_cam: np.ndarray, part: ScenePart, T_obj_cam: np.ndarray) -> float:
        _, sd = _signed_distance_in_bounds(part.model.mesh, transform_points(T_obj_cam, points_cam))
        return float(max(0.0, -sd.min())) if sd.size else 0.0

    def plausibility(self, name: str, tol: float = 0.005, part_tol: float | None = None) -> Plausibility:
        """Penetration estimate of part ``name`` and the plausible/implausible decision."""
        if name not in self.parts:
            raise InputError(f"part {name!r} not in the scene (parts: {sorted(self.parts)})")
        part_tol = 1.6 * tol if part_tol is None else part_tol
        p = self.parts[name]
        P = self.part_points(name)
        centre = transform_points(p.T_cam_obj, mesh_bounds(p.model.mesh).mean(axis=0)[None])[0]
        s = self.static_penetration(P, centre)
        pp, who = self.part_penetration(name)
        notes = []
        if s > tol:
            notes.append(f"penetrates the static cell geometry by {s * 1e3:.1f} mm (tol {tol * 1e3:.1f} mm)")
        if pp > part_tol:
            notes.append(f"penetrates part {who} by {pp * 1e3:.1f} mm (tol {part_tol * 1e3:.1f} mm)")
        plausible = s <= tol and pp <= part_tol
        worst = "static" if s >= pp else who
        return Plausibility(plausible, float(max(s, pp)), float(s), float(pp),
                            worst if max(s, pp) > 0 else "", notes)

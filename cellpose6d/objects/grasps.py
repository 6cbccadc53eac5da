"""Antipodal parallel-jaw grasp sampling in the object frame, collision-checked with python-fcl.

Grasp frame = the gripper TCP frame of ``cellpose6d.objects.gripper`` / ``GraspSet``: z is the
approach direction (palm -> part), x the jaw closing direction, origin midway between the
finger pads' centre lines. The two contacts of a grasp lie at TCP + d z +/- (width / 2) x, with d one
of ``CONTACT_OFFSETS`` (where along the pads the part is held).

Algorithm (documented in objects/README.md):
1. ``n_contacts`` area-weighted surface samples p with outward normals n.
2. From each p a ray along -n (into the material) collects every later surface crossing q.
   A crossing where the surface is left again (outward normal n_q within the friction cone
   of the ray direction, half angle atan(mu)) makes an antipodal contact pair (p, q):
   closing along x = (q - p)/|q - p| pushes both contacts against their surface normals.
   Pairs of width |q - p| outside [min_opening, max_opening - margin] are dropped.
3. For each pair, ``n_approach`` approach directions z evenly spaced (random phase) around x,
   each with the contacts at the ``contact_offsets`` positions along the pads.
4. A candidate is kept when the gripper opened to width + margin (palm and both fingers,
   ``gripper_objects``) does not touch the part's surface (fcl BVHModel) and no gripper box
   centre lies inside the part (a BVH is a surface only, so a box fully inside would pass).
5. Score in [0, 1]: 0.6 * antipodal quality (1 - angle(n_q, x) / cone angle) + 0.4 * centring
   (1 - distance of the centre of mass from the grasp axis / half the bbox diagonal).
6. At most ``n`` grasps: farthest point sampling over (centre, approach, closing axis) for
   coverage, then sorted by score. Deterministic given ``seed``.
"""
from __future__ import annotations

import fcl
import numpy as np
import trimesh

from ..cell import GripperGeometry
from .gripper import gripper_boxes, gripper_objects
from ..geometry.sampling import farthest_point_sampling
from ..render.model_crop import mesh_scene
from .model import GraspSet

# A fixed generic direction to make a grasp's closing axis sign canonical: the parallel
# gripper is symmetric under 180 deg about its approach axis, so (x, y) and (-x, -y) are one grasp.
_CANON = np.array([0.5773, 0.5774, 0.5775])
# Contact positions along the pads (m, TCP z): near the tips, at the pad centre line, deep.
CONTACT_OFFSETS = (0.006, 0.0, -0.015)


def mesh_bvh(mesh: trimesh.Trimesh) -> fcl.CollisionObject:
    """fcl CollisionObject of the mesh surface (BVHModel, identity pose, metres)."""
    bvh = fcl.BVHModel()
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int32)
    bvh.beginModel(len(v), len(f))
    bvh.addSubModel(v, f)
    bvh.endModel()
    return fcl.CollisionObject(bvh, fcl.Transform())


def gripper_collides(part: fcl.CollisionObject, gripper: GripperGeometry, T_obj_tcp: np.ndarray,
                     opening: float) -> bool:
    """True when the gripper at ``T_obj_tcp`` (4x4, object frame) opened to ``opening`` (m)
    touches the part surface."""
    for _, obj in gripper_objects(gripper, T_obj_tcp, opening):
        if fcl.collide(part, obj, fcl.CollisionRequest(), fcl.CollisionResult()) > 0:
            return True
    return False


def _perp_basis(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (M, 3) each, orthonormal to the unit vectors a (M, 3)."""
    helper = np.where(np.abs(a[:, [0]]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    u = np.cross(a, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(a, u)


def antipodal_pairs(mesh: trimesh.Trimesh, n_contacts: int, mu: float, max_width: float,
                    min_width: float, seed: int, scene=None) -> dict[str, np.ndarray]:
    """Antipodal contact pairs: dict with p, q (M, 3) contacts (m), axis (M, 3) unit p->q,
    width (M,), angle (M,) angle between n_q and the axis (rad)."""
    import open3d as o3d

    pts, fi = trimesh.sample.sample_surface(mesh, n_contacts, seed=seed)
    nrm = np.asarray(mesh.face_normals[fi], dtype=np.float64)
    sc = scene if scene is not None else mesh_scene(mesh)
    rays = np.hstack([pts - 1e-6 * nrm, -nrm]).astype(np.float32)
    hits = sc.list_intersections(o3d.core.Tensor(rays))
    ri = hits["ray_ids"].numpy().astype(np.int64)
    ti = hits["primitive_ids"].numpy().astype(np.int64)
    t = hits["t_hit"].numpy().astype(np.float64)
    p, a = pts[ri], -nrm[ri]
    width = t + 1e-6
    cos_q = np.einsum("ij,ij->i", mesh.face_normals[ti], a)
    ok = (width > max(min_width, 1e-4)) & (width <= max_width) & (cos_q >= np.cos(np.arctan(mu)))
    order = np.lexsort((width[ok], ri[ok]))  # deterministic order: by ray, then distance
    idx = np.flatnonzero(ok)[order]
    return {"p": p[idx], "q": p[idx] + width[idx, None] * a[idx], "axis": a[idx], "width": width[idx],
            "angle": np.arccos(np.clip(cos_q[idx], -1, 1))}


def sample_antipodal_grasps(mesh: trimesh.Trimesh, gripper: GripperGeometry | None = None, n: int = 150,
                            seed: int = 0, *, n_contacts: int = 400, n_approach: int = 8, mu: float = 0.4,
                            margin: float = 0.008, max_candidates: int = 9000,
                            contact_offsets: tuple[float, ...] = CONTACT_OFFSETS) -> GraspSet:
    """Collision-free antipodal grasps of ``mesh`` (metres, object frame) for ``gripper``.

    Args:
        n: at most this many grasps are returned (fewer when fewer are feasible).
        n_contacts: surface samples used as first contacts.
        n_approach: approach directions tried around each grasp axis.
        mu: friction coefficient; friction cone half angle atan(mu).
        margin: extra opening (m, total over both sides) at which collision is checked.
        max_candidates: cap on candidate poses collision-checked (random, seeded subset of pairs).
        contact_offsets: where along the finger pads (m, TCP z) the contacts sit; one candidate
            per offset, so that grasps near the finger tips or deep in the jaws are offered too.
    Returns a GraspSet: T_obj_grasp (G, 4, 4), widths (G,) contact distance (m), scores (G,).
    """
    g = gripper or GripperGeometry()
    rng = np.random.default_rng(seed)
    scene = mesh_scene(mesh)
    pr = antipodal_pairs(mesh, n_contacts, mu, g.max_opening - margin, g.min_opening, seed, scene)
    m = len(pr["width"])
    if m == 0:
        return GraspSet.empty()
    offs = np.asarray(contact_offsets, dtype=np.float64)
    per_pair = n_approach * len(offs)
    if m * per_pair > max_candidates:
        keep = np.sort(rng.choice(m, size=max(1, max_candidates // per_pair), replace=False))
        pr = {k: v[keep] for k, v in pr.items()}
        m = len(keep)
    x = pr["axis"]
    centre = 0.5 * (pr["p"] + pr["q"])
    u, v = _perp_basis(x)
    # candidate (pair i, approach k, offset j) flattened in that order
    th = rng.uniform(0, 2 * np.pi, size=(m, 1)) + 2 * np.pi * np.arange(n_approach)[None, :] / n_approach
    z = (np.cos(th)[..., None] * u[:, None, :] + np.sin(th)[..., None] * v[:, None, :])  # (m, k, 3)
    z = np.repeat(z[:, :, None, :], len(offs), axis=2).reshape(-1, 3)
    d = np.tile(offs, m * n_approach)
    pair = np.repeat(np.arange(m), per_pair)
    xr = x[pair]
    T = np.tile(np.eye(4), (len(z), 1, 1))
    T[:, :3, 0], T[:, :3, 1], T[:, :3, 2] = xr, np.cross(z, xr), z
    # contacts sit at TCP + d z on the pads: d > 0 towards the finger tips, d < 0 deeper
    T[:, :3, 3] = centre[pair] - d[:, None] * z
    w = pr["width"][pair]
    free = _collision_free(mesh_bvh(mesh), g, T, w + margin)
    T, w = T[free], w[free]
    if len(T) == 0:
        return GraspSet.empty()
    com = np.asarray(mesh.center_mass if mesh.is_watertight else mesh.bounds.mean(0))
    half_d = 0.5 * float(np.linalg.norm(mesh.extents))
    r = com - (T[:, :3, 3] + d[free, None] * T[:, :3, 2])  # from the contact midpoint
    xa = T[:, :3, 0]
    d_axis = np.linalg.norm(r - np.einsum("ij,ij->i", r, xa)[:, None] * xa, axis=1)
    ang = pr["angle"][pair][free]
    s = np.clip(0.6 * (1 - ang / np.arctan(mu)) + 0.4 * np.clip(1 - d_axis / half_d, 0, 1), 0, 1)
    inside = _boxes_inside(mesh, g, T, w + margin, scene)
    T, w, s = T[~inside], w[~inside], s[~inside]
    if len(T) == 0:
        return GraspSet.empty()
    T = canonical_grasps(T)
    if len(T) > n:
        feat = np.hstack([T[:, :3, 3] / half_d, 0.5 * T[:, :3, 2], 0.5 * T[:, :3, 0]])
        sel = farthest_point_sampling(feat, n, start=int(np.argmax(s)))
        T, w, s = T[sel], w[sel], s[sel]
    order = np.lexsort((np.arange(len(s)), -s))
    return GraspSet(T[order], w[order], s[order])


def _collision_free(part: fcl.CollisionObject, g: GripperGeometry, T: np.ndarray, opening: np.ndarray
                    ) -> np.ndarray:
    """(G,) True where the gripper at T (G,4,4) opened to ``opening`` (G,) misses the part.
    Same boxes as ``gripper_objects``, but the fcl objects are reused (only moved) for speed."""
    names = [nm for nm, _, _ in gripper_boxes(g, 0.0)]
    probes = [fcl.CollisionObject(fcl.Box(*size), fcl.Transform()) for _, size, _ in gripper_boxes(g, 0.0)]
    order = [names.index("finger_left"), names.index("finger_right"), names.index("palm")]
    free = np.ones(len(T), dtype=bool)
    for i in range(len(T)):
        R = T[i, :3, :3]
        boxes = gripper_boxes(g, float(opening[i]))
        for j in order:
            probes[j].setTransform(fcl.Transform(R, R @ boxes[j][2] + T[i, :3, 3]))
            if fcl.collide(part, probes[j], fcl.CollisionRequest(), fcl.CollisionResult()) > 0:
                free[i] = False
                break
    return free


def canonical_grasps(T: np.ndarray) -> np.ndarray:
    """(G, 4, 4) grasps with the closing axis x turned (with y) to the fixed canonical sign:
    the same physical grasp, since the jaws are interchangeable."""
    T = np.array(T, dtype=np.float64, copy=True)
    flip = T[:, :3, 0] @ _CANON < 0
    T[flip, :3, 0] *= -1
    T[flip, :3, 1] *= -1
    return T


def _boxes_inside(mesh: trimesh.Trimesh, g: GripperGeometry, T: np.ndarray, opening: np.ndarray,
                  scene) -> np.ndarray:
    """(G,) True where a gripper box centre lies inside the (watertight) part."""
    if not mesh.is_watertight:
        return np.zeros(len(T), dtype=bool)
    pts = []
    for i in range(len(T)):
        for _, _, c in gripper_boxes(g, float(opening[i])):
            pts.append(T[i, :3, :3] @ c + T[i, :3, 3])
    import open3d as o3d

    occ = scene.compute_occupancy(o3d.core.Tensor(np.array(pts, dtype=np.float32))).numpy()
    inside = (occ > 0.5).reshape(len(T), -1)
    return inside.any(axis=1)


def ensure_grasps(model, gripper: GripperGeometry | None = None, n: int = 150, seed: int = 0):
    """Sample the model's grasps in place if it has none (e.g. BOP libraries load without);
    returns the model's GraspSet."""
    if len(model.grasps) == 0:
        model.grasps = sample_antipodal_grasps(model.mesh, gripper, n=n, seed=seed)
    return model.grasps

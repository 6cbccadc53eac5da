"""The collision stage's exact shortcuts: oriented-box separation against fcl, quaternions
computed per row or for part of a batch as quat_wxyz gives them, cached mesh bounds."""
import fcl
import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from cellpose6d.collide.grasps import BROAD_PHASE_PAD_M, _Quats, obb_separation
from cellpose6d.collide.scene import quat_wxyz, quat_wxyz_each
from cellpose6d.render.model_crop import mesh_bounds


def _box(h, R, c):
    return fcl.CollisionObject(fcl.Box(*(2 * h)), fcl.Transform(quat_wxyz(R), c))


def test_obb_separation_agrees_with_fcl_and_bounds_its_distance():
    rng = np.random.default_rng(11)
    n = 600
    ha, hb = rng.uniform(0.003, 0.05, (n, 3)), rng.uniform(0.003, 0.05, (n, 3))
    Ra = Rotation.random(n, random_state=1).as_matrix()
    Rb = Rotation.random(n, random_state=2).as_matrix()
    Ra[::3] = np.eye(3)  # axis-aligned static boxes, as in the cell
    Rb[1::3] = Ra[1::3] @ Rotation.from_euler("z", rng.uniform(0, 6, (len(Rb[1::3]), 1))).as_matrix()  # parallel edges
    ca, cb = rng.uniform(-0.06, 0.06, (n, 3)), rng.uniform(-0.06, 0.06, (n, 3))
    sep = obb_separation(ca, Ra, ha, cb, Rb, hb)
    assert sep.shape == (n,)
    creq = fcl.CollisionRequest()
    dreq = fcl.DistanceRequest(gjk_solver_type=fcl.GJKSolverType.GST_INDEP)
    n_sep = n_hit = 0
    for i in range(n):
        a, b = _box(ha[i], Ra[i], ca[i]), _box(hb[i], Rb[i], cb[i])
        res = fcl.CollisionResult()
        fcl.collide(a, b, creq, res)
        if sep[i] > BROAD_PHASE_PAD_M:
            n_sep += 1
            assert not res.is_collision
            assert sep[i] <= fcl.distance(a, b, dreq, fcl.DistanceResult()) + 1e-9
        elif sep[i] < -BROAD_PHASE_PAD_M:
            n_hit += 1
            assert res.is_collision
    assert n_sep > 100 and n_hit > 100
    # broadcasting: (n, 1) boxes against (1, m) boxes
    grid = obb_separation(ca[:5, None], Ra[:5, None], ha[:5, None], cb[None, :7], Rb[None, :7], hb[None, :7])
    assert grid.shape == (5, 7) and grid[2, 3] == obb_separation(ca[2], Ra[2], ha[2], cb[3], Rb[3], hb[3])


def test_quaternions_per_row_and_of_part_of_a_batch_are_quat_wxyz_bits():
    rng = np.random.default_rng(3)
    R = Rotation.random(40, random_state=4).as_matrix()
    R[::2] += rng.normal(0, 1e-7, R[::2].shape)   # poses born in float32: not orthonormal to 1e-9
    each = quat_wxyz_each(R)
    assert all(np.array_equal(each[i], quat_wxyz(R[i])) for i in range(len(R)))
    q = _Quats(R)
    for rows in (np.arange(1, 40, 2), np.arange(40), np.array([0, 5, 7])):  # valid only, mixed, mixed
        cache, idx, flag = q.batch(rows)
        assert flag == bool(rows.size and np.all(rows % 2 == 1))
        assert np.array_equal(cache.get(idx, flag), quat_wxyz(R[rows]))


def test_mesh_bounds_are_trimesh_bounds_and_cached():
    m = trimesh.creation.box((0.02, 0.03, 0.04))
    b = mesh_bounds(m)
    assert np.array_equal(b, m.bounds) and mesh_bounds(m) is b and not b.flags.writeable

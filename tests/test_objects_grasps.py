"""Antipodal grasps: collision-free, antipodal, really enclosing the part, deterministic."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from cellpose6d.cell import GripperGeometry
from cellpose6d.objects.gripper import gripper_boxes
from cellpose6d.objects import load_builtin
from cellpose6d.objects.grasps import CONTACT_OFFSETS, gripper_collides, mesh_bvh, sample_antipodal_grasps

G = GripperGeometry()
MU = 0.4


@pytest.fixture(scope="module")
def lib():
    return load_builtin()


def test_shipped_grasp_counts_and_fields(lib):
    for m in lib:
        gs = m.grasps
        assert 50 <= len(gs) <= 200, m.name
        assert np.all((gs.widths > 0) & (gs.widths <= G.max_opening))
        assert np.all((gs.scores >= 0) & (gs.scores <= 1))
        assert np.all(np.diff(gs.scores) <= 1e-12), "sorted best first"
        R = gs.T_obj_grasp[:, :3, :3]
        np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
        assert np.allclose(np.linalg.det(R), 1.0)


@pytest.mark.parametrize("name", ["l_bracket", "flange", "hex_nut", "pipe_tee", "stepped_shaft", "housing",
                                  "spacer_ring"])
def test_grasps_collision_free_antipodal_and_enclosing(lib, name):
    m = lib[name]
    part = mesh_bvh(m.mesh)
    gs = m.grasps
    cone = np.arctan(MU)
    for T, w in zip(gs.T_obj_grasp, gs.widths):
        # open (width + margin): no contact with the part
        assert not gripper_collides(part, G, T, w + 0.008)
        # closed 2 mm past the contacts: the fingers hit the part, so it really is between the jaws
        assert gripper_collides(part, G, T, max(w - 0.002, 0.0))
    # antipodal: contacts at TCP + d z +/- x w/2 (d one of CONTACT_OFFSETS) lie on the surface,
    # with normals along -x / +x within the friction cone
    x, z, c = gs.T_obj_grasp[:, :3, 0], gs.T_obj_grasp[:, :3, 2], gs.T_obj_grasp[:, :3, 3]
    best = np.full(len(gs), np.inf)
    cos_ok = np.zeros(len(gs), dtype=bool)
    for d in CONTACT_OFFSETS:
        dist_sum, cos_min = 0.0, np.inf
        ds, cs = [], []
        for sign in (-1.0, 1.0):
            q = c + d * z + sign * 0.5 * gs.widths[:, None] * x
            _, dist, tri = trimesh.proximity.closest_point(m.mesh, q)
            ds.append(dist)
            cs.append(np.einsum("ij,ij->i", m.mesh.face_normals[tri], sign * x))
        dd = np.maximum(ds[0], ds[1])
        better = dd < best
        best[better] = dd[better]
        cos_ok[better] = np.minimum(cs[0], cs[1])[better] >= np.cos(cone) - 1e-6
    assert np.median(best) < 1e-6 and best.max() < 5e-4
    assert np.mean(cos_ok[best < 1e-6]) > 0.99  # closest face may be a neighbour at an edge
    # approach directions vary (not all grasps from one side)
    z = gs.T_obj_grasp[:, :3, 2]
    assert np.linalg.norm(z.mean(0)) < 0.8


def test_grasp_boxes_not_inside_part(lib):
    m = lib["housing"]
    for T, w in zip(m.grasps.T_obj_grasp, m.grasps.widths):
        centres = np.array([T[:3, :3] @ c + T[:3, 3] for _, _, c in gripper_boxes(G, w + 0.008)])
        assert not m.mesh.contains(centres).any()


def test_sampling_deterministic_and_respects_gripper(lib):
    mesh = lib["hex_nut"].mesh
    a = sample_antipodal_grasps(mesh, G, n=60, seed=1)
    b = sample_antipodal_grasps(mesh, G, n=60, seed=1)
    np.testing.assert_array_equal(a.T_obj_grasp, b.T_obj_grasp)
    np.testing.assert_array_equal(a.scores, b.scores)
    assert len(a) == 60
    # a gripper that cannot open to the nut's 19 mm thickness finds no grasp
    tiny = GripperGeometry(max_opening=0.015)
    assert len(sample_antipodal_grasps(mesh, tiny, n=60, seed=1)) == 0


def test_grasp_through_a_box_too_wide_is_absent():
    # a 120 mm cube cannot be grasped by an 85 mm gripper at all
    cube = trimesh.creation.box(extents=(0.12, 0.12, 0.12))
    assert len(sample_antipodal_grasps(cube, G, n=50)) == 0
    # a 40 mm cube can, at width 40 mm only
    small = trimesh.creation.box(extents=(0.04, 0.04, 0.04))
    gs = sample_antipodal_grasps(small, G, n=50)
    assert len(gs) > 0
    np.testing.assert_allclose(gs.widths, 0.04, atol=1e-6)

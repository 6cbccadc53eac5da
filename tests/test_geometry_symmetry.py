"""Symmetry transform sets and symmetry-aware pose distance."""
import numpy as np
import trimesh

from cellpose6d.geometry.rotations import geodesic_angle, random_rotations, rotation_about_axis
from cellpose6d.geometry.symmetry import (closest_symmetric_pose, symmetric_pose_distance,
                                          symmetry_transforms)
from cellpose6d.geometry.transforms import make_pose
from cellpose6d.objects.model import ContinuousSymmetry, ObjectModel


def flip(axis, centre=(0.0, 0.0, 0.0)):
    R = rotation_about_axis(axis, np.pi)
    return make_pose(R, np.asarray(centre) - R @ np.asarray(centre))


def box_model():
    ext = np.array([0.08, 0.05, 0.03])
    return ObjectModel("box", 1, trimesh.creation.box(ext), float(np.linalg.norm(ext)),
                       symmetries_discrete=np.stack([flip([1, 0, 0]), flip([0, 1, 0]), flip([0, 0, 1])]))


def cylinder_model(offset=(0.0, 0.0, 0.0)):
    m = trimesh.creation.cylinder(0.02, 0.06)
    m.apply_translation(offset)
    return ObjectModel("cyl", 2, m, 0.072, symmetries_discrete=flip([1, 0, 0], offset)[None],
                       symmetries_continuous=[ContinuousSymmetry(np.array([0.0, 0, 1]), np.array(offset, float))])


def plain_model():
    return ObjectModel("plain", 3, trimesh.creation.box([0.08, 0.05, 0.03]), 0.1)


def test_transform_counts_identity_first_and_shape_preserved():
    box = box_model()
    S = symmetry_transforms(box)
    assert S.shape == (4, 4, 4)
    np.testing.assert_allclose(S[0], np.eye(4))
    V = box.mesh.vertices
    for s in S:  # each maps the vertex set onto itself
        W = V @ s[:3, :3].T + s[:3, 3]
        d = np.linalg.norm(W[:, None] - V[None], axis=2).min(1)
        assert d.max() < 1e-12
    cyl = cylinder_model(offset=(0.01, -0.02, 0.0))
    S = symmetry_transforms(cyl, n_continuous=12)
    assert S.shape == (24, 4, 4)
    np.testing.assert_allclose(S[0], np.eye(4), atol=1e-12)
    # rotations about an axis through the offset keep the axis points fixed
    p = np.array([0.01, -0.02, 0.013])
    np.testing.assert_allclose(S[:12, :3, :3] @ p + S[:12, :3, 3], np.broadcast_to(p, (12, 3)), atol=1e-12)
    assert symmetry_transforms(plain_model()).shape == (1, 4, 4)


def test_symmetric_equivalent_pose_has_zero_distance():
    T = make_pose(random_rotations(1, seed=0)[0], [0.1, -0.05, 0.7])
    box = box_model()
    r, t = symmetric_pose_distance(T, T @ flip([0, 1, 0]), box)
    assert r < 1e-9 and t < 1e-12
    for offset in [(0, 0, 0), (0.01, -0.02, 0.0)]:
        cyl = cylinder_model(offset)
        S = symmetry_transforms(cyl, n_continuous=360)
        Tb = T @ S[360 + 73]  # an arbitrary continuous angle composed with the flip
        r, t = symmetric_pose_distance(T, Tb, cyl)
        assert r < 1e-7 and t < 1e-9
        # an off-grid angle too (closed form, not the grid)
        Sc = make_pose(rotation_about_axis([0, 0, 1], 0.123456), np.array(offset) - rotation_about_axis([0, 0, 1], 0.123456) @ offset)
        r, t = symmetric_pose_distance(T, T @ Sc, cyl)
        assert r < 1e-7 and t < 1e-9


def test_non_symmetric_is_plain_distance():
    Ta = make_pose(random_rotations(1, seed=1)[0], [0, 0, 0.5])
    Tb = make_pose(random_rotations(1, seed=2)[0], [0.03, 0, 0.5])
    r, t = symmetric_pose_distance(Ta, Tb, plain_model())
    assert np.isclose(r, geodesic_angle(Ta[:3, :3], Tb[:3, :3]))
    assert np.isclose(t, 0.03)
    # symmetry can only reduce the distance
    r2, _ = symmetric_pose_distance(Ta, Tb, box_model())
    assert r2 <= r + 1e-12


def test_closed_form_beats_or_matches_dense_grid():
    cyl = cylinder_model()
    Rs = random_rotations(20, seed=3)
    for i in range(0, 20, 2):
        Ta = make_pose(Rs[i], [0, 0, 0.5])
        Tb = make_pose(Rs[i + 1], [0, 0, 0.5])
        r, _ = symmetric_pose_distance(Ta, Tb, cyl)
        grid = Tb @ symmetry_transforms(cyl, n_continuous=720)
        rg = geodesic_angle(Ta[:3, :3][None], grid[:, :3, :3]).min()
        assert r <= rg + 1e-9 and rg - r < np.deg2rad(0.5)
        # closed form: the angle between the symmetry axes mapped by both poses (or its flip)
        za, zb = Ta[:3, 2], Tb[:3, 2]
        assert np.isclose(r, np.arccos(min(1.0, abs(za @ zb))), atol=1e-7)
        Tc = closest_symmetric_pose(Ta, Tb, cyl)
        assert np.isclose(geodesic_angle(Ta[:3, :3], Tc[:3, :3]), r)

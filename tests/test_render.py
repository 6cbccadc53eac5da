"""Ray-cast renderer: depth is z (not ray length), ids, normals, occlusion, caching, errors; model crops
and the per-call caches."""
import numpy as np
import pytest
import trimesh

from cellpose6d.errors import InputError, ModelError
from cellpose6d.geometry.transforms import backproject, invert, make_pose
from cellpose6d.render.raycast import Renderer, render_depth
from cellpose6d.types import CameraIntrinsics

K = CameraIntrinsics(150.0, 150.0, 79.5, 59.5, 160, 120)


def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def test_plane_depth_is_z_not_ray_length():
    # A large box whose front face is the plane z = 0.5 m: every pixel must read exactly 0.5.
    box = trimesh.creation.box((2.0, 2.0, 0.2))
    depth, ids = render_depth([box], [make_pose(np.eye(3), [0, 0, 0.6])], K)
    assert depth.dtype == np.float32 and ids.dtype == np.int32 and depth.shape == (120, 160)
    assert np.all(ids == 0)
    np.testing.assert_allclose(depth, 0.5, atol=1e-6)


def test_backprojected_points_lie_on_mesh_and_ids_respect_occlusion():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.05)
    box = trimesh.creation.box((0.3, 0.3, 0.02))
    poses = [make_pose(np.eye(3), [0.02, 0.0, 0.4]), make_pose(_rot_x(0.3), [0, 0, 0.6])]
    r = Renderer([sphere, box])
    out = r.render(poses, K)
    assert set(np.unique(out.ids)) == {-1, 0, 1}
    pts = backproject(out.depth, K, out.ids == 0)
    d = np.abs(np.linalg.norm(pts - poses[0][:3, 3], axis=1) - 0.05)
    assert np.median(d) < 2e-4  # the icosphere's faceting
    # the sphere occludes the box: the pixel at the sphere centre sees the sphere
    u = int(round(K.fx * 0.02 / 0.4 + K.cx)); v = int(round(K.cy))
    assert out.ids[v, u] == 0
    # normals are unit and face the camera on the sphere
    n = out.normals[out.ids == 0]
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-4)
    assert np.all(n[:, 2] < 0.05)


def test_world_frame_poses_with_extrinsic_match_camera_frame_render():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.04)
    T_world_obj = make_pose(_rot_x(0.5), [0.3, -0.1, 0.05])
    T_world_cam = make_pose(_rot_x(np.pi), [0.3, -0.1, 0.6])  # looking down
    T_cam_world = invert(T_world_cam)
    r = Renderer([sphere])
    a = r.render([T_world_obj], K, T_cam_world=T_cam_world)
    b = render_depth([sphere], [T_cam_world @ T_world_obj], K)[0]
    np.testing.assert_allclose(a.depth, b, atol=1e-5)
    assert (a.depth > 0).sum() > 100


def test_static_geometry_ids_and_alone_mask():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.04)
    wall = trimesh.creation.box((1.0, 1.0, 0.05))
    wall.apply_translation([0.0, 0.0, 0.3])  # in front of the sphere: hides it completely
    r = Renderer([sphere])
    P = make_pose(np.eye(3), [0.0, 0.0, 0.5])
    out = r.render([P], K, extra_static=[wall])
    assert (out.ids == -2).any() and not (out.ids == 0).any()
    m, (u0, v0, u1, v1) = r.render_alone(0, P, K)
    alone = r.render([P], K).ids == 0
    assert m.sum() == alone.sum() > 0
    assert alone[v0:v1, u0:u1].sum() == alone.sum()


def test_bad_inputs():
    sphere = trimesh.creation.icosphere(radius=0.04)
    with pytest.raises(InputError):
        Renderer([sphere]).render([np.eye(3)], K)
    with pytest.raises(InputError):
        Renderer([sphere]).render([np.eye(4), np.eye(4)], K)
    with pytest.raises(ModelError):
        Renderer([trimesh.Trimesh()])


def test_model_crop_in_a_larger_box_and_once_per_pose_within_a_call_memo():
    from cellpose6d.geometry.memo import call_memo
    from cellpose6d.render.model_crop import render_model_crop

    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.03)
    T = make_pose(_rot_x(0.4), [0.01, -0.02, 0.4])
    R, (u0, v0, u1, v1) = render_model_crop(mesh, T, K)
    assert (R > 0).sum() > 100 and R.min() == 0.0  # the projected box has misses round the sphere
    # a larger box: the same depths inside the projected box, zeros (no hit) around it
    big, box = render_model_crop(mesh, T, K, (u0 - 7, v0 - 5, u1 + 9, v1 + 3))
    assert box == (u0 - 7, v0 - 5, u1 + 9, v1 + 3) and big.shape == (v1 - v0 + 8, u1 - u0 + 16)
    np.testing.assert_array_equal(big[5:-3, 7:-9], R)
    assert (big > 0).sum() == (R > 0).sum()
    assert render_model_crop(mesh, make_pose(np.eye(3), [0, 0, -0.4]), K) is None  # behind the camera
    # outside a call_memo each call casts afresh; inside, a pose is cast once (read-only)
    assert render_model_crop(mesh, T, K)[0] is not R
    with call_memo():
        a = render_model_crop(mesh, T, K)[0]
        assert render_model_crop(mesh, T.copy(), K)[0] is a and not a.flags.writeable
        np.testing.assert_array_equal(a, R)
        assert render_model_crop(mesh, T @ make_pose(_rot_x(0.1), [0, 0, 0]), K)[0] is not a
    assert render_model_crop(mesh, T, K)[0] is not a


def test_call_memo_computes_once_per_key_within_the_block():
    from cellpose6d.geometry.memo import call_memo, memoised

    calls = []
    with call_memo():
        pin = np.zeros(3)
        for _ in range(3):
            memoised(("k", id(pin)), (pin,), lambda: calls.append(1) or len(calls))
    assert memoised(("k", id(pin)), (pin,), lambda: calls.append(1) or len(calls)) == 2 and len(calls) == 2

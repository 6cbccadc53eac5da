"""Core types validate their inputs with typed errors."""
import numpy as np
import pytest

from cellpose6d import CameraIntrinsics, Frame, Instance
from cellpose6d.errors import InputError, IntrinsicsError, UnitsError
from cellpose6d.geometry.transforms import backproject, invert, make_pose, project, transform_points

K = CameraIntrinsics(500.0, 500.0, 32.0, 24.0, 64, 48)


def test_frame_ok_and_backprojection_roundtrip():
    d = np.full((48, 64), 0.8, np.float32)
    f = Frame(d, K)
    pts = backproject(f.depth, K)
    assert pts.shape == (48 * 64, 3)
    uv = project(K, pts)
    v, u = np.mgrid[0:48, 0:64]
    assert np.allclose(uv, np.stack([u.ravel(), v.ravel()], 1), atol=1e-9)


def test_from_raw_bop_scale():
    raw = np.full((48, 64), 8000, np.uint16)  # ycbv: 0.1 mm units
    f = Frame.from_raw(raw, K, depth_scale_m=0.1 / 1000)
    assert f.depth.dtype == np.float32 and np.allclose(f.depth, 0.8)


@pytest.mark.parametrize("bad, err", [
    (np.full((48, 64), 0.8, np.float64), InputError),          # wrong dtype
    (np.full((48, 64, 1), 0.8, np.float32), InputError),       # wrong shape
    (np.full((48, 64), np.nan, np.float32), InputError),       # NaN
    (np.full((48, 64), 800.0, np.float32), UnitsError),        # mm passed as m
    (np.full((40, 64), 0.8, np.float32), IntrinsicsError),     # size mismatch
])
def test_frame_rejects_bad_depth(bad, err):
    with pytest.raises(err):
        Frame(bad, K)


def test_frame_rejects_bad_rgb_and_pose():
    d = np.full((48, 64), 0.8, np.float32)
    with pytest.raises(InputError):
        Frame(d, K, rgb=np.zeros((48, 64, 3), np.float32))
    with pytest.raises(IntrinsicsError):
        Frame(d, K, rgb=np.zeros((40, 64, 3), np.uint8))
    with pytest.raises(InputError):
        Frame(d, K, T_base_cam=np.ones((4, 4)))
    with pytest.raises(InputError):
        Frame(None, K)


def test_intrinsics_validation():
    with pytest.raises(IntrinsicsError):
        CameraIntrinsics(-1, 500, 32, 24, 64, 48)
    with pytest.raises(IntrinsicsError):
        CameraIntrinsics(500, 500, 320, 24, 64, 48)  # principal point outside the image
    with pytest.raises(IntrinsicsError):
        CameraIntrinsics.from_K([1, 2, 3], 64, 48)
    assert CameraIntrinsics.from_K(K.K.ravel(), 64, 48) == K


def test_pose_helpers():
    rng = np.random.default_rng(0)
    from scipy.spatial.transform import Rotation

    T = make_pose(Rotation.random(random_state=1).as_matrix(), rng.normal(size=3))
    p = rng.normal(size=(10, 3))
    assert np.allclose(transform_points(invert(T), transform_points(T, p)), p)
    assert np.allclose(invert(np.stack([T, T]))[1] @ T, np.eye(4))


def test_instance_bbox():
    m = np.zeros((48, 64), bool)
    m[10:20, 5:9] = True
    assert Instance(m).bbox == (5, 10, 9, 20)

"""The instance pixels shared within a call memo: the same points as a full-frame
back-projection selected by the mask, computed once per (depth, mask); the instance points
with their depth averaged over the instance's own pixels."""
import numpy as np

from cellpose6d.geometry.memo import call_memo
from cellpose6d.geometry.transforms import (backproject, instance_points, mask_pixels, memo_mask_box,
                                             smoothed_instance_points, window_noise)
from cellpose6d.types import CameraIntrinsics, mask_box


def _scene():
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.4, 0.9, (48, 64)).astype(np.float32)
    depth[rng.random((48, 64)) < 0.2] = 0.0  # missing pixels
    mask = np.zeros((48, 64), bool)
    mask[10:30, 5:40] = rng.random((20, 35)) < 0.7
    return depth, mask, CameraIntrinsics(fx=60.0, fy=61.0, cx=31.5, cy=23.5, width=64, height=48)


def test_masked_backprojection_is_the_full_frame_selection_bitwise():
    depth, mask, K = _scene()
    full = backproject(depth, K, organised=True)
    sel = full[(depth > 0) & mask]  # row-major, as the masked back-projection promises
    for memo in (False, True):
        if memo:
            with call_memo():
                pts = backproject(depth, K, mask)
        else:
            pts = backproject(depth, K, mask)
        assert pts.dtype == np.float64 and pts.shape == sel.shape
        assert pts.tobytes() == sel.tobytes()
    empty = np.zeros_like(mask)
    assert backproject(depth, K, empty).shape == (0, 3)


def test_pixels_and_box_are_computed_once_per_memo():
    depth, mask, K = _scene()
    with call_memo():
        us, vs = mask_pixels(depth, mask)
        assert mask_pixels(depth, mask)[0] is us  # the memoised arrays
        assert memo_mask_box(mask) == mask_box(mask)
        pts = instance_points(depth, K, mask)
        assert instance_points(depth, K, mask) is pts
        other = mask.copy()  # another mask object: computed afresh
        assert mask_pixels(depth, other)[0] is not us
    vv, uu = np.nonzero((depth > 0) & mask)
    assert np.array_equal(us, uu) and np.array_equal(vs, vv)
    assert mask_pixels(depth, mask)[0] is not us  # outside a memo: every call computes


def test_smoothed_points_average_the_instance_pixels_only():
    K = CameraIntrinsics(fx=60.0, fy=60.0, cx=31.5, cy=23.5, width=64, height=48)
    u = np.arange(64)[None, :]
    plane = np.broadcast_to(0.5 + 0.001 * u, (48, 64)).astype(np.float32).copy()   # a tilted part
    depth = np.full((48, 64), 1.0, np.float32)                                    # background at 1 m
    mask = np.zeros((48, 64), bool)
    mask[10:30, 10:40] = True
    depth[mask] = plane[mask]
    depth[20, 20] = 0.0                                                           # a missing pixel
    plain = instance_points(depth, K, mask)
    assert np.array_equal(smoothed_instance_points(depth, K, mask, 0), plain)
    pts = smoothed_instance_points(depth, K, mask, 1)
    assert pts.shape == plain.shape                         # the same pixels, row-major, the missing one out
    # the x / y of each point follow its own pixel ray at the new depth
    assert np.allclose(pts[:, :2] / pts[:, 2:], plain[:, :2] / plain[:, 2:])
    z = pts[:, 2]
    # no background depth leaks in at the instance's edges (all within the part's 0.51-0.54 m)
    assert z.min() > 0.509 and z.max() < 0.541
    # away from edges and the hole a linear surface keeps its depth (the window's mean)
    vv, uu = np.nonzero((depth > 0) & mask)
    inner = (uu > 11) & (uu < 38) & (vv > 11) & (vv < 28) & ~((abs(uu - 20) <= 1) & (abs(vv - 20) <= 1))
    assert np.allclose(z[inner], plain[inner, 2], atol=1e-6)
    # independent noise: its spread falls by about the window's side (3)
    rng = np.random.default_rng(0)
    noisy = depth.copy()
    noisy[mask] = 0.5 + rng.normal(0.0, 0.004, int(mask.sum())).astype(np.float32)
    sm = smoothed_instance_points(noisy, K, mask, 1)[:, 2]
    vv, uu = np.nonzero(mask)
    inner = (uu > 10) & (uu < 39) & (vv > 10) & (vv < 29)
    assert 0.25 < sm[inner].std() / 0.004 < 0.42


def test_noise_estimate_and_the_noise_floor_of_smoothing():
    K = CameraIntrinsics(fx=60.0, fy=60.0, cx=31.5, cy=23.5, width=64, height=48)
    mask = np.zeros((48, 64), bool)
    mask[5:45, 5:60] = True
    rng = np.random.default_rng(1)
    depth = np.zeros((48, 64), np.float32)
    depth[mask] = 0.8 + rng.normal(0.0, 0.004, int(mask.sum())).astype(np.float32)
    plain = instance_points(depth, K, mask)
    z = plain[:, 2]
    sm = smoothed_instance_points(depth, K, mask, 1)[:, 2]
    vv, uu = np.nonzero(mask)
    full = (uu > 5) & (uu < 59) & (vv > 5) & (vv < 44)
    assert abs(window_noise(z - sm, full, 9) - 0.004) < 0.0004      # the 4 mm put in
    assert window_noise(z - sm, np.zeros_like(full), 9) == 0.0
    # below the floor the points are the plain ones, above it the averaged ones
    assert np.array_equal(smoothed_instance_points(depth, K, mask, 1, min_noise_m=0.005), plain)
    assert np.array_equal(smoothed_instance_points(depth, K, mask, 1, min_noise_m=0.003)[:, 2], sm)

"""The instance pixels shared within a call memo: the same points as a full-frame
back-projection selected by the mask, computed once per (depth, mask)."""
import numpy as np

from cellpose6d.geometry.memo import call_memo
from cellpose6d.geometry.transforms import backproject, instance_points, mask_pixels, memo_mask_box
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

"""build_crop's mask pixels: the crop box test and the depth window select the same pixels
whether or not the mask's box lies inside the crop's (the selection is skipped then)."""
import numpy as np

from cellpose6d.estimate.crops import CropConfig, build_crop, mask_box


def _reference_n_valid(depth, mask, box, window):
    cu, cv, side = box
    vs, us = np.nonzero(mask & (depth > 0))
    inside = (us >= cu - side / 2) & (us < cu + side / 2) & (vs >= cv - side / 2) & (vs < cv + side / 2)
    z = depth[vs[inside], us[inside]]
    return int(np.count_nonzero(np.abs(z - np.median(z)) <= window)) if window > 0 else int(inside.sum())


def test_crop_pixels_with_and_without_the_box_test():
    rng = np.random.default_rng(7)
    depth = rng.uniform(0.5, 0.6, (60, 80)).astype(np.float32)
    depth[20:25, 30:40] = 0.95  # background through the mask: outside a 0.15 m window
    depth[rng.random((60, 80)) < 0.1] = 0.0
    mask = np.zeros((60, 80), bool)
    mask[15:45, 20:60] = True
    rgb = rng.integers(0, 255, (60, 80, 3), dtype=np.uint8)
    cfg = CropConfig(crop_size=32, num_points=64, min_points=8, depth_window_m=0.15)
    full = mask_box(mask, cfg.margin)  # contains the mask: the box test is skipped
    cut = np.array([40.0, 30.0, 20.0])  # cuts the mask: the box test runs
    for box in (full, cut):
        c = build_crop(depth, 70.0, 70.0, 40.0, 30.0, mask, box, cfg, "rgbd", rgb=rgb)
        assert c.n_valid == _reference_n_valid(depth, mask, box, cfg.depth_window_m)
        c8 = build_crop(depth, 70.0, 70.0, 40.0, 30.0, mask.astype(np.uint8), box, cfg, "rgbd", rgb=rgb)
        assert c8.points.tobytes() == c.points.tobytes() and c8.n_valid == c.n_valid
    assert build_crop(depth, 70.0, 70.0, 40.0, 30.0, mask, full, cfg, "rgbd", rgb=rgb).n_valid > \
        build_crop(depth, 70.0, 70.0, 40.0, 30.0, mask, cut, cfg, "rgbd", rgb=rgb).n_valid

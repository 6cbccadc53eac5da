"""Centre-voting segmenter's post-processing shortcuts give what the plain computation gives:
the mean shift that re-tests only the seeds that moved, OpenCV's nearest-neighbour source
indices, masks of a crop placed straight into the frame."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from cellpose6d.segment.centervote import CenterVoteSegmenter, Pinhole, _nearest_source, cluster_votes, vote_seeds

WEIGHTS = Path(__file__).resolve().parents[1] / "objects" / "weights" / "centervote-rgbd.pt"


def _mean_shift_all_seeds(P: np.ndarray, bandwidth: float, max_iter: int = 10, max_seeds: int = 100,
                          max_points: int = 4000) -> np.ndarray:
    """The seeds after the flat-kernel iteration that moves every seed in every pass (the
    seeding and products of :func:`cluster_votes`)."""
    seeds = vote_seeds(P, bandwidth, max_seeds)
    Q = P[:: max(1, int(np.ceil(len(P) / max_points)))]
    QQ = (Q * Q).sum(1)
    for _ in range(max_iter):
        ab = seeds @ Q.T
        ab *= 2.0
        d = (seeds * seeds).sum(1)[:, None] + QQ[None, :]
        d -= ab
        Wm = d <= bandwidth * bandwidth
        n = Wm.sum(1).astype(np.float64)
        new = np.where(n[:, None] > 0, (Wm.astype(np.float64) @ Q) / np.maximum(n, 1)[:, None], seeds)
        shift = np.abs(new - seeds).max()
        seeds = new
        if shift < 1e-4 * bandwidth:
            break
    return seeds


@pytest.mark.parametrize("seed", range(6))
def test_mean_shift_moving_only_the_seeds_that_moved_gives_the_same_modes(seed):
    rng = np.random.default_rng(seed)
    parts = []
    for _ in range(int(rng.integers(1, 9))):  # blobs of 1-700 votes, some a single vote
        c = rng.normal(0, 0.12, 3) + [0.0, 0.0, 0.9]
        parts.append(c + rng.normal(0, 0.004 + 0.01 * rng.random(), (int(rng.integers(1, 700)), 3)))
    P = np.concatenate(parts)
    modes, lab = cluster_votes(P, 0.03, min_votes=1)
    ref = _mean_shift_all_seeds(P, 0.03)
    # every returned mode is bitwise one of the reference's seeds, each vote goes to its nearest mode
    assert all((ref == m).all(1).any() for m in modes)
    d = ((P[:, None, :] - modes[None]) ** 2).sum(-1)
    near = lab >= 0
    assert near.any() and (np.argmin(d[near], 1) == lab[near]).all()


def test_nearest_source_indices_are_opencvs():
    rng = np.random.default_rng(0)
    for h, w, H, W in ((120, 160, 480, 640), (120, 160, 347, 463), (120, 160, 240, 320), (240, 320, 301, 401),
                       (96, 128, 480, 640), (7, 5, 33, 64)):
        src = rng.integers(0, 2 ** 30, (h, w)).astype(np.int32)
        full = cv2.resize(src, (W, H), interpolation=cv2.INTER_NEAREST)
        assert np.array_equal(src[_nearest_source(h, H)[:, None], _nearest_source(w, W)[None, :]], full)


@pytest.mark.skipif(not WEIGHTS.is_file(), reason="shipped centervote-rgbd weights not present")
def test_crop_masks_are_placed_in_the_frame_with_their_pixels():
    seg = CenterVoteSegmenter("rgbd", sphere_factor=0, min_area_frac=0, min_pixels=10)
    h, w = 60, 80
    probs = np.zeros((len(seg.obj_names) + 1, h, w), np.float32)
    probs[0] = 1.0
    off = np.zeros((3, h, w))
    yy, xx = np.mgrid[0:h, 0:w]
    for cu, cv, r, c in ((20, 25, 6, 0), (55, 30, 5, 2)):
        m = (xx - cu) ** 2 + (yy - cv) ** 2 <= r * r
        probs[:, m] = 0.0
        probs[1 + c, m] = 1.0
        off[0][m] = (cu - xx[m]) * 2.0
        off[1][m] = (cv - yy[m]) * 2.0
    maps = {"probs": probs, "offsets": off, "depth_filled": np.full((2 * h, 2 * w), 0.6, np.float32),
            "K": Pinhole(150.0, 150.0, 80.0, 60.0, 2 * w, 2 * h)}
    crop, frame, origin = (187, 251), (300, 400), (61, 47)
    plain = seg.instances_from_maps(maps, crop)
    placed, pixels = seg._instances_and_pixels(maps, crop, None, origin, frame)
    assert len(plain) == 2 and len(placed) == 2
    for a, b, idx in zip(plain, placed, pixels):
        want = np.zeros(frame, bool)
        want[origin[1]:origin[1] + crop[0], origin[0]:origin[0] + crop[1]] = a.mask
        assert np.array_equal(b.mask, want) and np.array_equal(idx, np.flatnonzero(want))
        assert b.obj_ids == a.obj_ids and b.obj_probs == a.obj_probs and b.score == a.score


def test_median_columns_is_numpys_median():
    from cellpose6d.segment.centervote import _median_columns

    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 10, 1001, 4000):
        P = rng.normal(0, 0.1, (n, 3)) + [0.0, 0.0, 0.8]
        P[: n // 3, 2] = 0.8  # ties
        assert np.array_equal(_median_columns(P), np.median(P, 0))

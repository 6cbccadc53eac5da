"""Farthest point sampling (deterministic given the start index)."""
from __future__ import annotations

import numpy as np


def farthest_point_sampling(points: np.ndarray, k: int, start: int | None = None,
                            seed: int = 0) -> np.ndarray:
    """Indices (k,) of ``k`` points of (N, 3) ``points`` chosen by farthest point sampling.

    Starts from ``start`` (default: the point farthest from the centroid, which makes the
    result independent of point order up to ties); ``seed`` only breaks the k > N case,
    where indices repeat. O(N k).
    """
    pts = np.asarray(points, dtype=np.float64)
    n = len(pts)
    if n == 0 or k <= 0:
        return np.zeros(0, dtype=np.int64)
    if k >= n:
        rng = np.random.default_rng(seed)
        extra = rng.choice(n, size=k - n, replace=True) if k > n else np.zeros(0, dtype=np.int64)
        return np.concatenate([np.arange(n), extra]).astype(np.int64)
    if start is None:
        start = int(np.argmax(np.linalg.norm(pts - pts.mean(0), axis=1)))
    idx = np.empty(k, dtype=np.int64)
    idx[0] = start
    d = np.linalg.norm(pts - pts[start], axis=1)
    for i in range(1, k):
        idx[i] = int(np.argmax(d))
        d = np.minimum(d, np.linalg.norm(pts - pts[idx[i]], axis=1))
    return idx

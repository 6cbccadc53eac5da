"""Small point-cloud helpers shared by the point-based stages: input checks, voxel
subsampling, and pinning Open3D's thread count and seed (for run-to-run determinism)."""
from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import Callable, Iterator, Sequence, TypeVar

import numpy as np

from ..errors import InputError


def check_points(points: np.ndarray, what: str = "observed") -> np.ndarray:
    """(N, 3) finite float64 points (m) or InputError."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"{what} points must be (N, 3) metres, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise InputError(f"{what} points contain NaN/inf")
    return p


def check_pose(T: np.ndarray, what: str = "T_init") -> np.ndarray:
    """A finite 4x4 float64 pose or InputError."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError(f"{what}: expected a finite 4x4 pose, got shape {T.shape}")
    return T


def voxel_subsample(points: np.ndarray, voxel: float, max_points: int | None = None,
                    seed: int = 0) -> np.ndarray:
    """Voxel-grid subsample of (N, 3) points: one averaged point per occupied ``voxel``-sized
    cell (m; <= 0 = off), then at most ``max_points`` of them at random (seeded)."""
    if voxel > 0 and len(points) > 0:
        import open3d as o3d

        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))
        points = np.asarray(pcd.voxel_down_sample(float(voxel)).points)
    if max_points is not None and len(points) > max_points:
        idx = np.random.default_rng(seed).choice(len(points), size=int(max_points), replace=False)
        points = points[np.sort(idx)]
    return points


# Open3D's thread count and random generator are process-global; every block that sets
# them holds this lock, so two pipelines in two threads cannot change each other's settings.
_OPEN3D_LOCK = threading.RLock()
# Worker threads of :func:`map_pinned` run inside their caller's block: .pinned = its thread count.
_WORKER = threading.local()
_T = TypeVar("_T")
_R = TypeVar("_R")


@contextmanager
def open3d_threads(n: int | None = 1, seed: int | None = None) -> Iterator[None]:
    """Run the block with Open3D (OpenMP/TBB) limited to ``n`` threads and, when ``seed`` is
    given, its global random generator seeded; the previous thread count is restored on exit.

    Holds a process-wide re-entrant lock for the whole block. Open3D's multi-threaded ICP and
    RANSAC reduce in a thread-dependent order (ICP results differ bitwise from run to run
    with 2 threads), and RANSAC draws its samples per thread: one thread plus a seed set
    right before the call is what makes them repeatable. ``n=None`` keeps the thread count."""
    import open3d as o3d

    pinned = getattr(_WORKER, "pinned", None)
    if pinned is not None:
        # the caller's block holds the lock for this worker; anything else would deadlock
        if seed is not None or (n is not None and int(n) != pinned):
            raise RuntimeError(f"open3d_threads(n={n}, seed={seed}) inside map_pinned's workers (pinned to "
                               f"{pinned} thread): only unseeded calls with that thread count may run there")
        yield
        return
    with _OPEN3D_LOCK:
        prev = o3d.utility.get_max_threads()
        change = n is not None and int(n) != prev  # nested blocks: set once, at the outermost
        if change:
            o3d.utility.set_max_threads(int(n))
        try:
            if seed is not None:
                o3d.utility.random.seed(int(seed))
            yield
        finally:
            if change:
                o3d.utility.set_max_threads(int(prev))


def map_pinned(fn: Callable[[_T], _R], items: Sequence[_T], workers: int) -> list[_R]:
    """``[fn(x) for x in items]`` on up to ``workers`` threads, results in input order.

    For per-part work that spends its time in Open3D calls, which release the GIL: the block
    runs with Open3D pinned to one thread (holding the lock of :func:`open3d_threads`, which
    the workers' own unseeded one-thread blocks then pass through) and the caller's call memo
    shared with the workers. Each item's result is what the serial loop gives, bitwise.
    ``workers <= 1`` or fewer than 2 items: the serial loop in this thread.
    """
    items = list(items)
    if int(workers) <= 1 or len(items) < 2:
        return [fn(x) for x in items]
    from .memo import current_memo, joined_memo

    memo = current_memo()

    def run(x: _T) -> _R:
        _WORKER.pinned = 1
        try:
            with joined_memo(memo):
                return fn(x)
        finally:
            _WORKER.pinned = None

    with open3d_threads(1), ThreadPoolExecutor(max_workers=min(int(workers), len(items))) as ex:
        return list(ex.map(run, items))

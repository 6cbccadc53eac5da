"""Pose helpers (4x4 ``T_a_b``) and back-projection of depth to points.

>>> import numpy as np
>>> T = make_pose(np.eye(3), [0.1, 0.0, 0.0])
>>> transform_points(T, np.zeros((1, 3)))
array([[0.1, 0. , 0. ]])
"""
from __future__ import annotations

import cv2
import numpy as np

from ..types import CameraIntrinsics, mask_box

# Neighbouring pixels lie on one surface when their depths differ by less than
# DEPTH_STEP_M + DEPTH_STEP_REL * z (z m): the rule the classical segmenter's components, the
# learned segmenter's mask growth and the verifier's averaging band share.
DEPTH_STEP_M = 0.004
DEPTH_STEP_REL = 0.01


def make_pose(R: np.ndarray, t) -> np.ndarray:
    """4x4 float64 pose from a 3x3 rotation and a 3-vector translation (metres)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 pose (or a batch (..., 4, 4)), exact for rotations."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Ti = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    Ti[..., :3, :3] = Rt
    Ti[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    Ti[..., 3, 3] = 1.0
    return Ti


def transform_points(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a 4x4 pose to (N, 3) points: returns ``pts @ R.T + t`` (same dtype as float64)."""
    pts = np.asarray(pts, dtype=np.float64)
    # einsum, not ``pts @ R.T``: an (N, 3) x (3, 3) matmul goes through BLAS threads and was
    # measured ~7x slower for 300k points on a busy 2-core machine (84 ms vs 12 ms).
    return np.einsum("ij,nj->ni", T[:3, :3], pts) + T[:3, 3]


def backproject(depth: np.ndarray, K: CameraIntrinsics, mask: np.ndarray | None = None,
                organised: bool = False) -> np.ndarray:
    """Back-project a (H, W) depth map (metres, 0 = missing) to camera-frame points.

    Returns (N, 3) float64 points of valid pixels (inside ``mask`` when given), in row-major
    pixel order; with ``organised=True`` returns (H, W, 3) with zeros at missing pixels.
    """
    H, W = depth.shape
    if not organised:
        # Only the selected pixels: a small instance mask costs microseconds, not a full-image grid.
        if mask is not None:
            us, vs = mask_pixels(depth, mask)
            return pixel_points(us, vs, depth[vs, us].astype(np.float64), K)
        vs, us = np.nonzero(depth > 0)
        return pixel_points(us, vs, depth[vs, us].astype(np.float64), K)
    v, u = np.mgrid[0:H, 0:W]
    z = depth.astype(np.float64)
    x = (u - K.cx) * z / K.fx
    y = (v - K.cy) * z / K.fy
    return np.stack([x, y, z], axis=-1)


def memo_mask_box(mask: np.ndarray) -> tuple[int, int, int, int]:
    """:func:`~cellpose6d.types.mask_box` of a (H, W) mask, once per mask within a ``call_memo``
    (the crops, the back-projection and their callers ask for the same masks' boxes)."""
    from .memo import memoised

    return memoised(("mask_box", id(mask)), (mask,), lambda: mask_box(mask))


def mask_pixels(depth: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(us, vs) int64 (n,) pixel coordinates of the pixels of ``mask`` (H, W) with depth > 0,
    in row-major order; once per (depth, mask) within a ``call_memo`` (the crops and the
    instance points take the same pixels; callers must not write into them)."""
    from .memo import memoised

    def pixels() -> tuple[np.ndarray, np.ndarray]:
        # Only the mask's box is scanned (np.nonzero of a whole frame costs ~2 ms).
        m = np.asarray(mask).astype(bool, copy=False)
        u0, v0, u1, v1 = memo_mask_box(m)
        vs, us = np.nonzero((depth[v0:v1, u0:u1] > 0) & m[v0:v1, u0:u1])
        return us + u0, vs + v0

    return memoised(("mask_pixels", id(depth), id(mask)), (depth, mask), pixels)


def pixel_points(u: np.ndarray, v: np.ndarray, z: np.ndarray, K: CameraIntrinsics) -> np.ndarray:
    """(n, 3) camera-frame points (m) of pixels (u, v) (n,) with depths z (n,) m (float64)."""
    return np.stack([(u - K.cx) * z / K.fx, (v - K.cy) * z / K.fy, z], axis=1)


def instance_points(depth: np.ndarray, K: CameraIntrinsics, mask: np.ndarray) -> np.ndarray:
    """``backproject(depth, K, mask)``, once per (depth, mask) within a ``call_memo``: the
    refiners and FPFH take the same instance points (and must not write into them)."""
    from .memo import memoised

    return memoised(("instance_points", id(depth), id(mask), K.fx, K.fy, K.cx, K.cy), (depth, mask),
                    lambda: backproject(depth, K, mask))


def instance_depth_smoothing(depth: np.ndarray, mask: np.ndarray, radius_px: int
                             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """The instance's pixels of ``mask`` with depth > 0 (:func:`mask_pixels`: ``us``, ``vs``
    int64 (n,), row-major), each depth replaced by the mean depth of the instance's valid
    pixels in the (2 radius_px + 1)^2 window around it (``zs`` (n,) float64, m; only the
    instance's own pixels are averaged, so its edges do not take the background's depth),
    and the instance's per-pixel depth noise (m) estimated from the differences to those
    means (:func:`window_noise`). Once per (depth, mask, radius) within a ``call_memo``: the
    refiners and the verifier take the same. ``radius_px`` >= 1."""
    r = int(radius_px)
    from .memo import memoised

    def smoothing() -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        us, vs = mask_pixels(depth, mask)
        if us.size == 0:
            return us, vs, np.zeros(0), 0.0
        H, W = depth.shape
        u0, v0 = max(int(us.min()) - r, 0), max(int(vs.min()) - r, 0)
        u1, v1 = min(int(us.max()) + r + 1, W), min(int(vs.max()) + r + 1, H)
        crop = np.ascontiguousarray(depth[v0:v1, u0:u1])
        flat = (vs - v0) * (u1 - u0) + (us - u0)  # crop-flat indices: 1-D takes cost a third of 2-D ones
        valid = np.zeros(crop.shape, np.float64)
        valid.ravel()[flat] = 1.0
        k = (2 * r + 1, 2 * r + 1)
        num = cv2.boxFilter(valid * crop, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
        den = cv2.boxFilter(valid, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
        n = den.ravel()[flat]
        zs = num.ravel()[flat] / n   # n >= 1: the pixel itself
        z = crop.ravel()[flat].astype(np.float64)
        return us, vs, zs, window_noise(z - zs, n == (2 * r + 1) ** 2, (2 * r + 1) ** 2)

    return memoised(("instance_depth_smoothing", id(depth), id(mask), r), (depth, mask), smoothing)


def averaged_instance_depth(depth: np.ndarray, mask: np.ndarray, radius_px: int, min_noise_m: float = 0.0
                            ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(us, vs, zs) of :func:`instance_depth_smoothing` where the instance's depth is to be
    averaged: it has pixels and its estimated per-pixel noise is at least ``min_noise_m`` (m;
    0 = always). None where it is kept as measured. The one gate the refiners and the
    verifier share."""
    us, vs, zs, noise = instance_depth_smoothing(depth, mask, radius_px)
    if us.size == 0 or noise < min_noise_m:
        return None
    return us, vs, zs


def check_smoothing(smooth_px, min_noise_m, error: type[Exception], who: str = "") -> tuple[int, float]:
    """(smooth_px, min_noise_m) as (int, float) when ``smooth_px`` is an integer window radius
    in [0, 5] px and ``min_noise_m`` a noise floor in [0, 0.05] m; else ``error`` naming
    ``who``'s parameter and the range expected."""
    if isinstance(smooth_px, bool) or not isinstance(smooth_px, (int, np.integer)) or not 0 <= smooth_px <= 5:
        raise error(f"{who}smooth_px must be an integer in [0, 5] pixels (window radius), got {smooth_px}")
    if isinstance(min_noise_m, bool) or not isinstance(min_noise_m, (int, float, np.number)) \
            or not 0.0 <= float(min_noise_m) <= 0.05:
        raise error(f"{who}smooth_min_noise_m must be in [0, 0.05] m, got {min_noise_m}")
    return int(smooth_px), float(min_noise_m)


def smoothed_instance_points(depth: np.ndarray, K: CameraIntrinsics, mask: np.ndarray, radius_px: int,
                             min_noise_m: float = 0.0) -> np.ndarray:
    """The instance's points (:func:`instance_points`: the pixels of ``mask`` with depth > 0,
    row-major) with each depth replaced by its window mean (:func:`instance_depth_smoothing`).
    Averaging n independent per-pixel depth errors divides their spread by sqrt(n) (3 for a
    3 x 3 window), which ICP needs where the sensor's noise is a sizeable fraction of the
    part. ``radius_px`` 0: the plain points. ``min_noise_m`` > 0: the plain points unless the
    instance's estimated per-pixel depth noise is at least that."""
    if int(radius_px) <= 0:
        return instance_points(depth, K, mask)
    from .memo import memoised

    def points() -> np.ndarray:
        avg = averaged_instance_depth(depth, mask, radius_px, min_noise_m)
        return instance_points(depth, K, mask) if avg is None else pixel_points(*avg, K)

    return memoised(("smoothed_instance_points", id(depth), id(mask), int(radius_px), float(min_noise_m),
                     K.fx, K.fy, K.cx, K.cy), (depth, mask), points)


def window_noise(residual: np.ndarray, full: np.ndarray, n_window: int) -> float:
    """Per-pixel depth noise (m, a standard deviation) from the differences ``residual`` (n,)
    of depths to the mean of their windows of ``n_window`` pixels, over the pixels whose
    window is ``full`` (n,) bool: the median absolute difference x 1.4826 (a Gaussian's sigma
    from its MAD), divided by sqrt(1 - 1 / n_window) (the pixel is in its own mean; sqrt(8/9)
    for 3 x 3). Robust to the few windows that straddle a crease. 0 without full windows."""
    r = np.abs(residual[full])
    if r.size == 0:
        return 0.0
    return float(1.4826 * np.median(r) / np.sqrt(1.0 - 1.0 / int(n_window)))


def project(K: CameraIntrinsics, pts: np.ndarray) -> np.ndarray:
    """Project (N, 3) camera-frame points (z > 0) to (N, 2) pixel coordinates (u, v)."""
    pts = np.asarray(pts, dtype=np.float64)
    z = np.where(np.abs(pts[:, 2]) < 1e-12, 1e-12, pts[:, 2])
    return np.stack([K.fx * pts[:, 0] / z + K.cx, K.fy * pts[:, 1] / z + K.cy], axis=1)

"""Normals from organised depth, the DMG6D normal-vector-angle image, depth hole filling.

Camera frame: x right, y down, z forward (see :class:`cellpose6d.types.CameraIntrinsics`).
Normals are unit vectors in the camera frame, oriented towards the camera
(``n . p <= 0`` for the back-projected point ``p``); a fronto-parallel plane has
``n = (0, 0, -1)``. Invalid pixels (missing depth, no valid neighbours) get ``n = 0``.

The normal-angle image (DMG6D Eq. 1) holds per pixel
``(a_x, a_y, a_z) = (arccos(n . x), arccos(n . y), arccos(n . z))`` with the camera axes
``x, y, z``; each angle in [0, pi] is mapped linearly to 0..255 and rounded half up
(``floor(a / pi * 255 + 0.5)``). A fronto-parallel plane gives (90, 90, 180) degrees
-> (128, 128, 255). Pixels without a normal are (0, 0, 0), which no valid normal can
produce (the three angles of a unit vector cannot all be 0).

>>> import numpy as np
>>> from cellpose6d.types import CameraIntrinsics
>>> K = CameraIntrinsics(500., 500., 16., 12., 32, 24)
>>> img = depth_to_normal_angle_image(np.full((24, 32), 0.8, np.float32), K)
>>> img[12, 16].tolist()
[128, 128, 255]
"""
from __future__ import annotations

import cv2
import numpy as np

from ..errors import InputError
from ..types import CameraIntrinsics


def _check_depth(depth, what: str = "depth") -> np.ndarray:
    d = np.asarray(depth)
    if d.ndim != 2:
        raise InputError(f"{what}: expected (H, W) metres, got shape {d.shape}")
    if d.dtype.kind != "f":
        raise InputError(f"{what}: expected float metres (0 = missing), got dtype {d.dtype}")
    if not np.all(np.isfinite(d)):
        raise InputError(f"{what}: contains NaN/inf; expected finite metres with 0 = missing")
    return d


def _intrinsics(K, shape: tuple[int, int]) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) from CameraIntrinsics (size checked), a 3x3 matrix or a 4-tuple.

    The last two allow crops, whose principal point may lie outside the crop.
    """
    if isinstance(K, CameraIntrinsics):
        if (K.height, K.width) != tuple(shape):
            raise InputError(f"depth is {shape[1]}x{shape[0]} (WxH) but intrinsics are for {K.width}x{K.height}")
        return K.fx, K.fy, K.cx, K.cy
    a = np.asarray(K, dtype=np.float64)
    if a.shape == (3, 3):
        return float(a[0, 0]), float(a[1, 1]), float(a[0, 2]), float(a[1, 2])
    if a.shape == (4,):
        return tuple(float(x) for x in a)  # type: ignore[return-value]
    raise InputError(f"K: expected CameraIntrinsics, a 3x3 matrix or (fx, fy, cx, cy), got shape {a.shape}")


def _tangent(P: np.ndarray, z: np.ndarray, valid: np.ndarray, axis: int, k: int,
             max_jump_rel: float) -> tuple[np.ndarray, np.ndarray]:
    """Tangent along image ``axis`` (0 = v, 1 = u) at every pixel: the mean of the usable
    one-sided differences to the neighbours at -k and +k (= the central difference when
    both are usable). Returns (H, W, 3) tangents and the (H, W) mask where one exists."""
    n = z.shape[axis]
    hi = [slice(None)] * 2
    lo = [slice(None)] * 2
    hi[axis], lo[axis] = slice(k, None), slice(0, n - k)
    hi, lo = tuple(hi), tuple(lo)
    za, zb = z[hi], z[lo]
    ok = valid[hi] & valid[lo] & (np.abs(za - zb) <= max_jump_rel * np.minimum(za, zb))
    D = np.where(ok[..., None], P[hi] - P[lo], 0.0)  # difference pixel(i + k) - pixel(i)
    acc = np.zeros_like(P)
    cnt = np.zeros(z.shape, np.float64)
    acc[lo] += D      # forward difference seen from pixel i
    cnt[lo] += ok
    acc[hi] += D      # backward difference seen from pixel i + k
    cnt[hi] += ok
    return acc / np.maximum(cnt, 1.0)[..., None], cnt > 0


def normals_from_depth(depth: np.ndarray, K, step: int = 1,
                       max_jump_rel: float = 0.02) -> np.ndarray:
    """Per-pixel unit normals (H, W, 3) float32, camera frame, facing the camera.

    Args:
        depth: (H, W) float metres, 0 = missing.
        K: CameraIntrinsics of the depth image, or for a crop a 3x3 matrix / (fx, fy, cx, cy)
            in crop pixel coordinates (principal point shifted by the crop origin).
        step: pixel distance of the neighbours used for the tangents (larger = smoother,
            less sensitive to sensor noise, blurrier at edges).
        max_jump_rel: a neighbour whose depth differs by more than ``max_jump_rel`` times
            the nearer of the two depths is across a depth discontinuity and not used
            (default 2 %: 2 cm at 1 m).

    Tangents are central differences of the back-projected points along u and v
    (one-sided at edges/holes); ``n = t_u x t_v``, flipped to face the camera. Pixels
    without depth or without a usable neighbour in both directions get 0.
    """
    d = _check_depth(depth)
    fx, fy, cx, cy = _intrinsics(K, d.shape)
    if step < 1:
        raise InputError(f"step must be >= 1 pixel, got {step}")
    z = d.astype(np.float64)
    valid = z > 0
    v, u = np.mgrid[0:d.shape[0], 0:d.shape[1]]
    P = np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], axis=-1)
    tu, ok_u = _tangent(P, z, valid, 1, step, max_jump_rel)
    tv, ok_v = _tangent(P, z, valid, 0, step, max_jump_rel)
    n = np.cross(tu, tv)
    norm = np.linalg.norm(n, axis=-1)
    good = valid & ok_u & ok_v & (norm > 1e-15)
    # unit length, zero where invalid, sign chosen so that n . p <= 0 (facing the camera)
    sgn = np.where(np.einsum("hwk,hwk->hw", n, P) > 0, -1.0, 1.0)
    scale = np.where(good, sgn / np.where(good, norm, 1.0), 0.0)
    return (n * scale[..., None]).astype(np.float32)


def normal_angles(normals: np.ndarray) -> np.ndarray:
    """(H, W, 3) unit normals -> (H, W, 3) float32 angles (rad, [0, pi]) to the camera x, y, z axes (DMG6D Eq. 1)."""
    n = np.asarray(normals, dtype=np.float64)
    if n.ndim < 1 or n.shape[-1] != 3:
        raise InputError(f"normals: expected (..., 3), got {n.shape}")
    return np.arccos(np.clip(n, -1.0, 1.0)).astype(np.float32)


def normal_angle_image(normals: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """DMG6D normal-vector-angle image: (H, W, 3) uint8, channel c = round(a_c / pi * 255).

    ``valid``: optional (H, W) bool; defaults to pixels with a non-zero normal. Invalid
    pixels are (0, 0, 0).
    """
    n = np.asarray(normals, dtype=np.float64)
    if n.ndim != 3 or n.shape[-1] != 3:
        raise InputError(f"normals: expected (H, W, 3), got {n.shape}")
    if valid is None:
        valid = np.any(n != 0, axis=-1)
    a = np.arccos(np.clip(n, -1.0, 1.0))
    img = np.floor(a / np.pi * 255.0 + 0.5).astype(np.uint8)
    return img * np.asarray(valid, dtype=bool)[..., None].astype(np.uint8)


def fill_depth_holes(depth: np.ndarray, kernel_sizes: tuple[int, ...] = (3, 5, 9, 15, 25),
                     mode: str = "mean", mask: np.ndarray | None = None) -> np.ndarray:
    """Multi-scale hole filling: missing pixels (0) take a value from valid neighbours.

    For each kernel size k (ascending), every still-missing pixel with at least one valid
    pixel in its k x k window is set to the window's ``mode`` statistic over valid pixels
    (valid = measured, or filled at an earlier, finer scale). Small holes are therefore
    filled from their immediate surroundings, larger ones progressively; holes wider than
    the largest kernel stay 0. Measured pixels are returned bit-for-bit unchanged.

    Args:
        depth: (H, W) float metres, 0 = missing.
        kernel_sizes: odd window sizes in pixels, ascending.
        mode: "mean" (smooth, bridges edges), "nearest" (the smallest depth in the window:
            foreground wins, as IP-Basic's dilation of inverted depth) or "farthest"
            (background wins, appropriate for occlusion shadows).
        mask: optional (H, W) bool; only pixels inside it are filled.

    Returns:
        (H, W) depth of the input dtype.
    """
    d = _check_depth(depth)
    if mode not in ("mean", "nearest", "farthest"):
        raise InputError(f"fill_depth_holes: mode must be 'mean', 'nearest' or 'farthest', got {mode!r}")
    if any(int(k) < 1 or int(k) % 2 == 0 for k in kernel_sizes):
        raise InputError(f"fill_depth_holes: kernel sizes must be odd and >= 1, got {kernel_sizes}")
    if mask is not None and np.shape(mask) != d.shape:
        raise InputError(f"fill_depth_holes: mask shape {np.shape(mask)} != depth shape {d.shape}")
    keep = d > 0
    # missing pixels hold 0, so a box sum of ``out`` is the sum over the valid ones
    out = np.where(keep, d, 0).astype(np.float64)
    allowed = np.ones(d.shape, bool) if mask is None else np.asarray(mask, dtype=bool)
    big = np.finfo(np.float64).max
    valid = keep.copy()
    for k in sorted(int(k) for k in kernel_sizes):
        holes = ~valid & allowed
        if not holes.any():
            break
        if not valid.any():
            break
        ker = np.ones((k, k), np.uint8)
        # window counts are small integers: exact in float32, and 8-bit input halves the pass
        cnt = cv2.boxFilter(valid.view(np.uint8), cv2.CV_32F, (k, k), normalize=False,
                            borderType=cv2.BORDER_CONSTANT)
        fill = holes & (cnt > 0.5)
        if mode == "mean":
            s = cv2.boxFilter(out, -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)
            out[fill] = s[fill] / cnt[fill]
            valid |= fill
            continue
        if mode == "nearest":
            val = cv2.erode(np.where(valid, out, big), ker, borderType=cv2.BORDER_CONSTANT, borderValue=big)
        else:
            val = cv2.dilate(out, ker, borderType=cv2.BORDER_CONSTANT, borderValue=0.0)
        out[fill] = val[fill]
        valid |= fill
    res = np.where(valid, out, d).astype(d.dtype)
    res[keep] = d[keep]  # exact, no float round trip
    return res


def depth_to_normal_angle_image(depth: np.ndarray, K, fill_holes: bool = True,
                                step: int = 1, max_jump_rel: float = 0.02,
                                kernel_sizes: tuple[int, ...] = (3, 5, 9)) -> np.ndarray:
    """Depth (H, W) metres -> DMG6D normal-angle image (H, W, 3) uint8.

    With ``fill_holes`` the depth is first hole-filled (mean mode, small kernels) so that
    sensor dropouts do not punch holes into the normals, as in DMG6D's preprocessing.
    """
    d = fill_depth_holes(depth, kernel_sizes=kernel_sizes) if fill_holes else _check_depth(depth)
    return normal_angle_image(normals_from_depth(d, K, step=step, max_jump_rel=max_jump_rel))

"""Depth-to-colour registration for RGB-D sensors whose depth and colour cameras differ,
and a depth-scale check against the calibration board's plane.

Registration: every valid depth pixel is back-projected with the depth camera's intrinsics
(undistorted to its ray), moved into the colour camera by ``T_color_depth`` (4x4, m) and
projected with the colour intrinsics (OpenCV distortion model); it fills the colour pixels
its footprint covers, the nearest surface winning (z-buffer). Values are never interpolated,
so an edge between a part and the bin floor stays an edge.

Depth-scale check: the board's pose in the colour image (PnP) predicts the depth of every
colour pixel on the board; the median ratio measured / predicted is the depth scale error.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import InputError, UnitsError
from ..types import CameraIntrinsics, _as_pose
from .boards import BoardDetector

SCALE_TOLERANCE = 0.01  # 1 % is about what a factory-calibrated depth sensor holds


def _dist(K: CameraIntrinsics) -> np.ndarray:
    return np.zeros(5) if K.dist is None else np.asarray(K.dist, dtype=np.float64)


def pixel_rays(K: CameraIntrinsics, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(N, 2) normalised undistorted coordinates of pixels (u, v) of camera ``K``."""
    pts = np.stack([u, v], axis=1).astype(np.float64).reshape(-1, 1, 2)
    if K.dist is None:
        return np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy], axis=1)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
    return cv2.undistortPoints(pts, K.K, _dist(K), None, np.eye(3), np.eye(3), crit).reshape(-1, 2)


def register_depth_to_color(depth: np.ndarray, K_depth: CameraIntrinsics, K_color: CameraIntrinsics,
                            T_color_depth: np.ndarray) -> np.ndarray:
    """Depth image in the colour camera.

    Args:
        depth: (Hd, Wd) float32 metres of the depth camera, 0 = missing.
        K_depth, K_color: the two cameras (``dist`` honoured on both).
        T_color_depth: 4x4 pose of the depth camera in the colour camera frame (m).
    Returns:
        (Hc, Wc) float32 colour-camera z in metres, 0 where no depth pixel lands.
    """
    depth = np.asarray(depth)
    if depth.dtype != np.float32 or depth.shape != (K_depth.height, K_depth.width):
        raise InputError(f"depth must be float32 metres of shape {(K_depth.height, K_depth.width)} (the depth "
                         f"camera's size), got {depth.dtype} {depth.shape}")
    T = _as_pose(T_color_depth, "T_color_depth")
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    n = pixel_rays(K_depth, u.astype(np.float64), v.astype(np.float64))
    P = np.column_stack([n * z[:, None], z]) @ T[:3, :3].T + T[:3, 3]
    front = P[:, 2] > 1e-6
    P, z = P[front], z[front]
    uv, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), K_color.K, _dist(K_color))
    uv = uv.reshape(-1, 2)
    zc = P[:, 2]
    # A depth pixel seen from the colour camera spans about this many colour pixels.
    half = 0.5 * np.maximum(K_color.fx / K_depth.fx * z / zc, 1.0)
    Wc, Hc = K_color.width, K_color.height
    zbuf = np.full(Hc * Wc, np.inf)
    r = int(np.ceil(half.max() - 0.5)) if half.size else 0
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            uu = np.rint(uv[:, 0] + dx).astype(np.int64)
            vv = np.rint(uv[:, 1] + dy).astype(np.int64)
            inside = (np.abs(uu - uv[:, 0]) <= half) & (np.abs(vv - uv[:, 1]) <= half) & \
                     (uu >= 0) & (uu < Wc) & (vv >= 0) & (vv < Hc)
            np.minimum.at(zbuf, vv[inside] * Wc + uu[inside], zc[inside])
    out = np.where(np.isfinite(zbuf), zbuf, 0.0).reshape(Hc, Wc)
    return out.astype(np.float32)


@dataclass
class DepthScaleReport:
    """``scale``: median measured / board-plane depth (1.0 = correct), ``residual_mm``: median
    absolute difference after correcting the scale, ``n_pixels`` compared, ``ok`` within
    ``SCALE_TOLERANCE``, ``suggested_depth_scale``: the depth scale (m per unit) that would
    make ``scale`` 1 given the one used."""

    scale: float
    residual_mm: float
    n_pixels: int
    ok: bool
    suggested_depth_scale: float | None = None

    def summary(self) -> dict:
        return {"scale": round(self.scale, 5), "residual_mm": round(self.residual_mm, 3), "n_pixels": self.n_pixels,
                "ok": self.ok, "suggested_depth_scale": self.suggested_depth_scale}


def depth_scale_check(depth_color: np.ndarray, color: np.ndarray, K_color: CameraIntrinsics,
                      detector: BoardDetector, depth_scale_used: float | None = None) -> DepthScaleReport:
    """Compare registered depth with the plane of the board detected in the colour image.

    Args:
        depth_color: (Hc, Wc) float32 metres in the colour camera (register first).
        color: the colour image (uint8) showing the board.
        depth_scale_used: metres per raw depth unit used to make ``depth_color`` (to report
            the corrected value).
    Raises InputError when the board is not found or too few depth pixels fall on it,
    UnitsError when the depth is off by a power-of-ten-like factor (wrong units).
    """
    det = detector.detect(color)
    if det is None:
        raise InputError("depth-scale check: board not found in the colour image; expected a view of the board")
    ok, rv, tv = cv2.solvePnP(det.object_points, det.image_points, K_color.K, _dist(K_color))
    if not ok:
        raise InputError("depth-scale check: PnP failed on the detected board")
    R = cv2.Rodrigues(rv)[0]
    hull = cv2.convexHull(det.image_points.astype(np.float32)).astype(np.int32)
    mask = np.zeros((K_color.height, K_color.width), np.uint8)
    cv2.fillConvexPoly(mask, hull, 1)
    mask = cv2.erode(mask, np.ones((5, 5), np.uint8)) > 0
    v, u = np.nonzero(mask & (depth_color > 0))
    if u.size < 50:
        raise InputError(f"depth-scale check: only {u.size} depth pixels on the board; expected >= 50 "
                         "(is the depth registered to this colour image?)")
    n = pixel_rays(K_color, u.astype(np.float64), v.astype(np.float64))
    normal, t = R[:, 2], np.asarray(tv).reshape(3)
    pred = float(normal @ t) / (n[:, 0] * normal[0] + n[:, 1] * normal[1] + normal[2])
    meas = depth_color[v, u].astype(np.float64)
    scale = float(np.median(meas / pred))
    if not 0.5 < scale < 2.0:
        raise UnitsError(f"depth is {scale:.4g}x the board-plane distance: the depth scale (metres per unit) is "
                         f"wrong by that factor; expected within {SCALE_TOLERANCE:.0%} of 1")
    resid = float(np.median(np.abs(meas / scale - pred))) * 1000
    ok_ = abs(scale - 1.0) <= SCALE_TOLERANCE
    sugg = None if depth_scale_used is None else float(depth_scale_used / scale)
    return DepthScaleReport(scale, resid, int(u.size), ok_, sugg)

"""Depth sensor noise model (see :class:`DepthNoiseConfig` for each effect and its numbers).

Pure functions of (clean depth, normals, config, rng): easy to test effect by effect.
"""
from __future__ import annotations

import cv2
import numpy as np

from ...types import CameraIntrinsics
from .config import DepthNoiseConfig


def axial_noise(z: np.ndarray, cfg: DepthNoiseConfig, rng: np.random.Generator) -> np.ndarray:
    """z + N(0, sigma(z)^2) on valid pixels (z > 0); float32 metres (float32 resolves
    0.1 um at 1 m, far below the noise)."""
    out = z.astype(np.float32, copy=True)
    if cfg.axial:
        e = rng.standard_normal(out.shape, dtype=np.float32)
        dz = out - np.float32(cfg.axial_z0)
        sigma = np.float32(cfg.axial_a) + np.float32(cfg.axial_b) * dz * dz
        out = np.where(out > 0, out + e * sigma, out)
    return out


def disparity_quantise(z: np.ndarray, step: float) -> np.ndarray:
    """Round inverse depth to multiples of ``step`` (1/m): depth steps of ``step * z^2``."""
    valid = z > 0
    w = np.maximum(np.round(np.reciprocal(np.where(valid, z, 1.0), dtype=np.float64) / step), 1.0)
    return np.where(valid, 1.0 / (w * step), 0.0).astype(z.dtype)


def viewing_cos(normals: np.ndarray, K: CameraIntrinsics) -> np.ndarray:
    """|cos| of the angle between each pixel's surface normal (camera frame) and its ray."""
    xu = ((np.arange(K.width) - K.cx) / K.fx).astype(np.float32)[None, :]
    yv = ((np.arange(K.height) - K.cy) / K.fy).astype(np.float32)[:, None]
    n = normals.astype(np.float32, copy=False)
    dot = n[..., 0] * xu + n[..., 1] * yv + n[..., 2]
    return np.abs(dot) / np.sqrt(xu * xu + yv * yv + 1.0)


def depth_edges(z: np.ndarray, jump_m: float, width_px: int) -> np.ndarray:
    """Pixels within ``width_px`` of a depth discontinuity (> ``jump_m`` between neighbours,
    missing pixels count as far away)."""
    zz = np.where(z > 0, z, 100.0).astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    jump = (cv2.dilate(zz, k) - cv2.erode(zz, k)) > jump_m
    if width_px > 1:
        jump = cv2.dilate(jump.astype(np.uint8), np.ones((2 * width_px - 1, 2 * width_px - 1), np.uint8)) > 0
    return jump


def random_holes(shape: tuple[int, int], cfg: DepthNoiseConfig, rng: np.random.Generator) -> np.ndarray:
    """Bool mask of missing pixels: Poisson number of random ellipses + isolated dropouts."""
    H, W = shape
    mask = np.zeros((H, W), np.uint8)
    n = rng.poisson(cfg.holes_per_mpx * H * W / 1e6)
    for _ in range(n):
        c = (int(rng.integers(0, W)), int(rng.integers(0, H)))
        ax = (max(1, int(round(rng.uniform(*cfg.holes_radius_px)))), max(1, int(round(rng.uniform(*cfg.holes_radius_px)))))
        cv2.ellipse(mask, c, ax, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    out = mask > 0
    if cfg.pixel_dropout_p > 0:
        out |= rng.random((H, W)) < cfg.pixel_dropout_p
    return out


def apply_depth_noise(depth: np.ndarray, normals: np.ndarray, K: CameraIntrinsics, cfg: DepthNoiseConfig,
                      rng: np.random.Generator) -> np.ndarray:
    """Noisy depth (H, W) float32 metres (0 = missing) from clean ray-cast depth (H, W) and
    camera-frame normals (H, W, 3). Dropout masks are computed on the clean depth (the
    physical cause), the axial noise and quantisation act on the values."""
    z = axial_noise(depth, cfg, rng)
    if cfg.disparity_quant:
        z = disparity_quantise(z, cfg.disparity_step)
    drop = np.zeros(depth.shape, bool)
    if cfg.grazing:
        drop |= (depth > 0) & (viewing_cos(normals, K) < np.cos(np.deg2rad(cfg.grazing_max_deg)))
    if cfg.edge_dropout:
        edges = depth_edges(depth, cfg.edge_jump_m, cfg.edge_width_px)
        drop |= edges & (rng.random(depth.shape) < cfg.edge_p)
    if cfg.holes:
        drop |= random_holes(depth.shape, cfg, rng)
    if cfg.range_limits:
        drop |= (z < cfg.min_range_m) | (z > cfg.max_range_m)
    z[drop] = 0.0
    z[z < 0] = 0.0
    return z

"""Depth sensor models (docs/sensors.md): the ``basic`` model of :class:`DepthNoiseConfig`, and
structured light (``kinect``), active stereo (``stereo``) and time of flight (``tof``), see
:class:`KinectConfig`, :class:`StereoConfig`, :class:`TofConfig` for each effect and its numbers.

Pure functions of (clean depth, normals, albedo, config, rng): easy to test effect by effect.
Depth maps are (H, W) float32 metres, 0 = missing; normals (H, W, 3) in the camera frame;
albedo (H, W) grey reflectance in [0, 1].
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from ...errors import ConfigError
from ...types import CameraIntrinsics
from .config import DepthNoiseConfig, KinectConfig, StereoConfig, TofConfig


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
                      rng: np.random.Generator, values: np.ndarray | None = None) -> np.ndarray:
    """Noisy depth (H, W) float32 metres (0 = missing) from clean ray-cast depth (H, W) and
    camera-frame normals (H, W, 3). Dropout masks are computed on the clean depth (the
    physical cause), the axial noise and quantisation act on the values: ``values`` when
    given (depth already altered by another effect, same shape), else the clean depth."""
    z = axial_noise(depth if values is None else values, cfg, rng)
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


# -- effects shared by the sensor models ----------------------------------------------------------
def _local_min_max(z: np.ndarray, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Min and max of the valid depths in each (2 radius + 1)^2 window (missing pixels ignored;
    a window without valid pixels gives min = 100, max = 0)."""
    valid = z > 0
    k = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    zmin = cv2.erode(np.where(valid, z, 100.0).astype(np.float32), k, borderType=cv2.BORDER_REPLICATE)
    zmax = cv2.dilate(np.where(valid, z, 0.0).astype(np.float32), k, borderType=cv2.BORDER_REPLICATE)
    return zmin, zmax


def flying_pixels(z: np.ndarray, jump_m: float, p: float, rng: np.random.Generator) -> np.ndarray:
    """Mixed ("flying") pixels: a valid pixel whose 3x3 neighbourhood spans a depth jump larger
    than ``jump_m`` gets, with probability ``p``, a depth uniform between the neighbourhood's
    nearest and farthest valid depth. Every other pixel is returned unchanged."""
    zmin, zmax = _local_min_max(z, 1)
    edge = (z > 0) & (zmax - zmin > jump_m)
    pick = rng.random(z.shape, dtype=np.float32) < np.float32(p)
    t = rng.random(z.shape, dtype=np.float32)
    return np.where(edge & pick, zmin + t * (zmax - zmin), z).astype(np.float32)


def emitter_shadow(z: np.ndarray, K: CameraIntrinsics, offset_x_m: float) -> np.ndarray:
    """Pixels an emitter (projector, second camera) at ``offset_x_m`` along the camera's x axis
    cannot see: rectified along x, pixel (u, z) lies on the emitter's column ``u - fx b / z``;
    it is occluded when a pixel further towards the emitter (larger u for b > 0) has a smaller
    emitter column, i.e. sits in front of it on the same emitter ray. Bool (H, W)."""
    valid = z > 0
    if offset_x_m == 0:
        return np.zeros(z.shape, bool)
    u = np.arange(z.shape[1], dtype=np.float64)[None, :]
    shift = K.fx * offset_x_m / np.where(valid, z, 1.0).astype(np.float64)
    col = u - shift
    if offset_x_m > 0:
        col = np.where(valid, col, np.inf)
        after = np.minimum.accumulate(col[:, ::-1], axis=1)[:, ::-1]  # min over j >= i
        after = np.concatenate([after[:, 1:], np.full((z.shape[0], 1), np.inf)], axis=1)
        return valid & (col > after + 1e-6)
    col = np.where(valid, col, -np.inf)
    before = np.maximum.accumulate(col, axis=1)
    before = np.concatenate([np.full((z.shape[0], 1), -np.inf), before[:, :-1]], axis=1)
    return valid & (col < before - 1e-6)


def edge_decay_dropout(z: np.ndarray, jump_m: float, p: float, decay_px: float,
                       rng: np.random.Generator) -> np.ndarray:
    """Missing near depth jumps: a pixel at distance d px (>= 1) from the nearest pixel of a jump
    larger than ``jump_m`` (:func:`depth_edges`, width 1) is dropped with probability
    ``p exp(-(d - 1) / decay_px)``; the jump pixels themselves (d = 0) with probability p. Bool."""
    edges = depth_edges(z, jump_m, 1)
    if not edges.any():
        return np.zeros(z.shape, bool)
    d = cv2.distanceTransform((~edges).astype(np.uint8), cv2.DIST_L2, 5)
    prob = np.float32(p) * np.exp(-np.maximum(d - 1.0, 0.0) / np.float32(decay_px))
    return (z > 0) & (rng.random(z.shape, dtype=np.float32) < prob)


def shift_image(z: np.ndarray, offset_px: np.ndarray) -> np.ndarray:
    """``z`` moved by ``offset_px`` = (dx, dy) px (out(u + dx, v + dy) = z(u, v)), nearest pixel;
    uncovered pixels are missing (0)."""
    H, W = z.shape
    M = np.array([[1.0, 0.0, float(offset_px[0])], [0.0, 1.0, float(offset_px[1])]], np.float64)
    return cv2.warpAffine(z, M, (W, H), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)


def dark_dropout(albedo: np.ndarray, lo: float, hi: float, rng: np.random.Generator) -> np.ndarray:
    """Missing where the surface is too dark for the sensor: probability 1 at albedo <= lo, 0 at
    albedo >= hi, linear between. Bool (H, W)."""
    p = np.clip((hi - albedo.astype(np.float32)) / np.float32(hi - lo), 0.0, 1.0)
    return rng.random(albedo.shape, dtype=np.float32) < p


def stereo_depth(z: np.ndarray, K: CameraIntrinsics, baseline_m: float, sigma_px: float, subpixel: float,
                 rng: np.random.Generator) -> np.ndarray:
    """Depth through the disparity domain: d = fx b / z + N(0, sigma_px^2), rounded to ``subpixel``
    px (0 = no rounding), back to z = fx b / d. Depth steps: ``subpixel z^2 / (fx b)``."""
    valid = z > 0
    fb = float(K.fx) * float(baseline_m)
    d = fb / np.where(valid, z, 1.0).astype(np.float64)
    if sigma_px > 0:
        d = d + sigma_px * rng.standard_normal(z.shape)
    if subpixel > 0:
        d = np.round(d / subpixel) * subpixel
    ok = valid & (d > 0)
    return np.where(ok, fb / np.where(ok, d, 1.0), 0.0).astype(np.float32)


def fatten_edges(z: np.ndarray, radius_px: int, jump_m: float) -> np.ndarray:
    """Block-matching edge fattening: a pixel with a valid depth more than ``jump_m`` nearer
    within ``radius_px`` (square window) takes that nearest depth."""
    if radius_px < 1:
        return z.astype(np.float32, copy=True)
    zmin, _ = _local_min_max(z, radius_px)
    return np.where((z > 0) & (z - zmin > jump_m), zmin, z).astype(np.float32)


def local_std(grey: np.ndarray, win_px: int) -> np.ndarray:
    """Standard deviation of ``grey`` (H, W) over a ``win_px`` square window (pixel noise first
    smoothed by a 3x3 box, as the matcher's census/SAD window averages it)."""
    g = cv2.blur(grey.astype(np.float32), (3, 3))
    m = cv2.blur(g, (win_px, win_px))
    m2 = cv2.blur(g * g, (win_px, win_px))
    return np.sqrt(np.maximum(m2 - m * m, 0.0))


def textureless_holes(z: np.ndarray, normals: np.ndarray, K: CameraIntrinsics, albedo: np.ndarray,
                      grey: np.ndarray, cfg: StereoConfig) -> np.ndarray:
    """Where stereo matching fails: no image texture (``local_std < texture_min``) and no usable
    pattern (the projector cannot reach the pixel, or ``albedo cos / z^2 < pattern_min``)."""
    valid = z > 0
    flat = local_std(grey, cfg.texture_win_px) < cfg.texture_min
    zz = np.where(valid, z, 1.0).astype(np.float32)
    strength = albedo.astype(np.float32) * viewing_cos(normals, K) / (zz * zz)
    no_pattern = emitter_shadow(z, K, cfg.projector_x_m) | (strength < cfg.pattern_min)
    return valid & flat & no_pattern


def tof_amplitude(z: np.ndarray, normals: np.ndarray, K: CameraIntrinsics, albedo: np.ndarray) -> np.ndarray:
    """Returned amplitude ``albedo cos(incidence) / z^2`` (1 = white frontal surface at 1 m); 0 where missing."""
    valid = z > 0
    zz = np.where(valid, z, 1.0).astype(np.float32)
    return np.where(valid, albedo.astype(np.float32) * viewing_cos(normals, K) / (zz * zz), 0.0).astype(np.float32)


def intensity_noise(z: np.ndarray, amplitude: np.ndarray, sigma_ref_m: float, sigma_max_m: float,
                    rng: np.random.Generator) -> np.ndarray:
    """z + N(0, sigma^2), sigma = min(sigma_ref / sqrt(amplitude), sigma_max) (shot noise of the
    returned light); missing pixels stay 0."""
    valid = z > 0
    sigma = np.minimum(np.float32(sigma_ref_m) / np.sqrt(np.maximum(amplitude, 1e-12)), np.float32(sigma_max_m))
    e = rng.standard_normal(z.shape, dtype=np.float32)
    return np.where(valid, z + e * sigma, 0.0).astype(np.float32)


def multipath_bias(z: np.ndarray, radius_px: int, gain: float, max_m: float, jump_m: float) -> np.ndarray:
    """Extra path length (m, >= 0) of multipath interference in concave corners.

    Concavity ``c = mean(1/z over the (2r + 1)^2 window) / (1/z) - 1``: inverse depth is linear
    in (u, v) on any plane, so c = 0 on planes, c < 0 on convex ridges and c > 0 where the
    surroundings are nearer than the pixel (a corner the light bounces in). Bias = ``gain z c``
    clipped to [0, max_m]; 0 where the window is not all valid or spans a depth jump larger than
    ``jump_m`` (occlusion edges are not corners)."""
    valid = z > 0
    w = np.where(valid, 1.0 / np.where(valid, z, 1.0), 0.0).astype(np.float64)
    n = 2 * radius_px + 1
    mean = cv2.blur(w, (n, n), borderType=cv2.BORDER_CONSTANT)
    full = cv2.blur(valid.astype(np.float64), (n, n), borderType=cv2.BORDER_CONSTANT) > 1 - 1e-9
    zmin, zmax = _local_min_max(z, radius_px)
    ok = valid & full & ((zmax - zmin) <= jump_m)
    c = np.where(ok, mean / np.where(valid, w, 1.0) - 1.0, 0.0)
    return np.clip(gain * np.where(valid, z, 0.0) * c, 0.0, max_m).astype(np.float32)


# -- the sensor models ------------------------------------------------------------------------------
def _base_dropout(depth: np.ndarray, normals: np.ndarray, K: CameraIntrinsics, base: DepthNoiseConfig,
                  rng: np.random.Generator) -> np.ndarray:
    """The ``basic`` model's grazing cut-off and random holes / isolated dropouts (bool)."""
    drop = np.zeros(depth.shape, bool)
    if base.grazing:
        drop |= (depth > 0) & (viewing_cos(normals, K) < np.cos(np.deg2rad(base.grazing_max_deg)))
    if base.holes:
        drop |= random_holes(depth.shape, base, rng)
    return drop


def apply_kinect(depth: np.ndarray, normals: np.ndarray, K: CameraIntrinsics, albedo: np.ndarray,
                 base: DepthNoiseConfig, cfg: KinectConfig, rng: np.random.Generator) -> np.ndarray:
    """Structured light: flying pixels on the clean depth, then the ``basic`` model (axial noise,
    disparity quantisation if ``cfg.disparity_quant``, grazing, silhouette dropout, holes, range)
    and the driver's output steps, then projector shadows,
    dark surfaces, dropout decaying with the distance to depth jumps, and the misregistration
    shift of the depth image."""
    values = flying_pixels(depth, cfg.flying_jump_m, cfg.flying_p, rng) if cfg.flying else None
    base = dataclasses.replace(base, disparity_quant=base.disparity_quant and cfg.disparity_quant,
                               edge_p=base.edge_p * cfg.silhouette_scale)
    z = apply_depth_noise(depth, normals, K, base, rng, values=values)
    if cfg.output_step_m > 0:
        z = (np.round(z / np.float32(cfg.output_step_m)) * np.float32(cfg.output_step_m)).astype(np.float32)
    drop = np.zeros(depth.shape, bool)
    if cfg.shadow:
        drop |= emitter_shadow(depth, K, cfg.projector_x_m)
    if cfg.dark:
        drop |= (depth > 0) & dark_dropout(albedo, cfg.dark_lo, cfg.dark_hi, rng)
    if cfg.edge_decay and cfg.edge_decay_p > 0:
        drop |= edge_decay_dropout(depth, cfg.flying_jump_m, cfg.edge_decay_p, cfg.edge_decay_px, rng)
    z[drop] = 0.0
    if cfg.misregistration_px > 0:
        z = shift_image(z, rng.uniform(-cfg.misregistration_px, cfg.misregistration_px, 2))
    return z


def apply_stereo(depth: np.ndarray, normals: np.ndarray, K: CameraIntrinsics, albedo: np.ndarray, grey: np.ndarray,
                 base: DepthNoiseConfig, cfg: StereoConfig, rng: np.random.Generator) -> np.ndarray:
    """Active stereo: disparity-domain noise and rounding, edge fattening, left-right occlusion
    and textureless holes, the basic model's grazing / holes, range limits. ``grey`` (H, W):
    the image the matcher sees (0..255)."""
    # Fattening follows the scene's depth edges, so it is decided on the true depth: after the
    # noise it would fire on the noise itself and pull every noisy surface towards its nearest
    # neighbours (a centimetre nearer at 1 m with the randomised look's disparity noise).
    z = fatten_edges(depth, cfg.fatten_px, cfg.fatten_jump_m)
    z = stereo_depth(z, K, cfg.baseline_m, cfg.disparity_sigma_px, cfg.subpixel, rng)
    drop = _base_dropout(depth, normals, K, base, rng)
    if cfg.occlusion:
        drop |= emitter_shadow(depth, K, cfg.baseline_m)
    if cfg.textureless:
        drop |= textureless_holes(depth, normals, K, albedo, grey, cfg)
    drop |= (z < cfg.min_range_m) | (z > cfg.max_range_m)
    z[drop] = 0.0
    return z


def apply_tof(depth: np.ndarray, normals: np.ndarray, K: CameraIntrinsics, albedo: np.ndarray,
              base: DepthNoiseConfig, cfg: TofConfig, rng: np.random.Generator) -> np.ndarray:
    """Time of flight: multipath bias in concave corners, flying pixels, amplitude-dependent
    noise and the low-amplitude cut, the basic model's grazing / holes, range limits."""
    z = depth.astype(np.float32, copy=True)
    if cfg.multipath:
        z = np.where(depth > 0, z + multipath_bias(depth, cfg.multipath_radius_px, cfg.multipath_gain,
                                                    cfg.multipath_max_m, cfg.flying_jump_m), 0.0).astype(np.float32)
    if cfg.flying:
        z = flying_pixels(z, cfg.flying_jump_m, cfg.flying_p, rng)
    amp = tof_amplitude(depth, normals, K, albedo)
    z = intensity_noise(z, amp, cfg.sigma_ref_m, cfg.sigma_max_m, rng)
    drop = _base_dropout(depth, normals, K, base, rng) | ((depth > 0) & (amp < cfg.amp_min))
    drop |= (z < cfg.min_range_m) | (z > cfg.max_range_m)
    z[drop] = 0.0
    return z


def apply_sensor(model: str, depth: np.ndarray, normals: np.ndarray, K: CameraIntrinsics, albedo: np.ndarray,
                 grey: np.ndarray, base: DepthNoiseConfig, params: KinectConfig | StereoConfig | TofConfig | None,
                 rng: np.random.Generator) -> np.ndarray:
    """Noisy depth of one view for ``model`` in basic / kinect / stereo / tof (``params``: that
    model's config; unused for basic)."""
    if model == "basic":
        return apply_depth_noise(depth, normals, K, base, rng)
    if model == "kinect":
        return apply_kinect(depth, normals, K, albedo, base, params, rng)
    if model == "stereo":
        return apply_stereo(depth, normals, K, albedo, grey, base, params, rng)
    if model == "tof":
        return apply_tof(depth, normals, K, albedo, base, params, rng)
    raise ConfigError(f"unknown sensor model {model!r}; expected basic, kinect, stereo or tof")

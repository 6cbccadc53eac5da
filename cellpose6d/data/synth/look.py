"""Randomised look of a rendered view (see :class:`LookConfig`): colours, materials, albedo
texture, several lights with Blinn-Phong highlights, and a per-view depth-sensor strength.

Draws come from their own generator (``look_rng``), so a pile's geometry and cameras are the
same whatever the look settings.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np

from ...types import CameraIntrinsics
from .config import DepthNoiseConfig, KinectConfig, LookConfig, StereoConfig, SynthConfig, TofConfig
from .shading import random_light_dir


def look_rng(seed: int, scene: int) -> np.random.Generator:
    """The look's own random stream of scene ``scene``."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(scene), 0x100C]))


def _hsv_to_rgb(h: float, s: float, v: float) -> np.ndarray:
    """h in [0, 1), s in [0, 1], v in 0..255 -> (3,) float RGB 0..255."""
    i = int(h * 6.0) % 6
    f = h * 6.0 - int(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    return np.array([(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i], float)


def random_color(cfg: LookConfig, rng: np.random.Generator) -> np.ndarray:
    return _hsv_to_rgb(rng.uniform(0, 1), rng.uniform(*cfg.saturation), rng.uniform(*cfg.value))


@dataclass
class PileLook:
    """Per-pile draws: albedo (0..255) and material (specular strength, exponent) per renderer id."""

    albedo: dict[int, np.ndarray]
    specular: dict[int, float]
    shininess: dict[int, float]


def sample_pile_look(model_colors: list[np.ndarray], static_ids: list[int], cfg: LookConfig,
                     rng: np.random.Generator) -> PileLook:
    """Part ``k`` (renderer id k) gets a random colour with probability ``p_random_part_color``
    (else its model colour); statics (bin, table) and the background (id -1) random colours,
    matte."""
    alb, spec, shin = {}, {}, {}
    for k, c in enumerate(model_colors):
        alb[k] = random_color(cfg, rng) if rng.random() < cfg.p_random_part_color else np.asarray(c, float).reshape(3)
        spec[k] = float(rng.uniform(*cfg.specular))
        shin[k] = float(rng.uniform(*cfg.shininess))
    for i in list(static_ids) + [-1]:
        alb[i] = random_color(cfg, rng)
        spec[i], shin[i] = 0.0, 1.0
    return PileLook(alb, spec, shin)


def view_noise(base: DepthNoiseConfig, cfg: LookConfig, rng: np.random.Generator) -> DepthNoiseConfig:
    """The sensor of one view: ``base`` with its strength drawn from the look's ranges."""
    s = float(rng.uniform(*cfg.depth_noise_scale))
    d = float(rng.uniform(*cfg.dropout_scale))
    return dataclasses.replace(base, axial_a=base.axial_a * s, axial_b=base.axial_b * s,
                               disparity_step=base.disparity_step * max(s, 0.5),
                               holes_per_mpx=base.holes_per_mpx * d, pixel_dropout_p=min(0.2, base.pixel_dropout_p * d),
                               edge_p=float(rng.uniform(*cfg.edge_p)),
                               grazing_max_deg=float(rng.uniform(*cfg.grazing_max_deg)))


def view_sensor(cfg: SynthConfig, rng: np.random.Generator) -> tuple[str, KinectConfig | StereoConfig | TofConfig]:
    """The depth-sensor model of one view and its parameters: ``cfg.sensor``, or for ``mixed``
    one of kinect / stereo / tof with probability proportional to its ``weight``. With the look
    enabled the model's own value noise (stereo disparity sigma, ToF sigma) is scaled by a factor
    drawn in ``look.depth_noise_scale`` (the structured-light model's axial noise is scaled by
    :func:`view_noise`)."""
    name = cfg.sensor
    if name == "mixed":
        names = ("kinect", "stereo", "tof")
        w = np.array([getattr(cfg, n).weight for n in names], float)
        name = names[int(np.searchsorted(np.cumsum(w / w.sum()), rng.random(), side="right").clip(0, 2))]
    params = getattr(cfg, name)
    if cfg.look.enabled and name != "kinect":
        s = float(rng.uniform(*cfg.look.depth_noise_scale))
        params = (dataclasses.replace(params, disparity_sigma_px=params.disparity_sigma_px * s) if name == "stereo"
                  else dataclasses.replace(params, sigma_ref_m=params.sigma_ref_m * s))
    return name, params


def _smooth_field(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """Zero-mean smooth random field in about [-1, 1] (a coarse random grid, bicubic upsampled)."""
    H, W = shape
    g = rng.uniform(-1, 1, (int(rng.integers(3, 12)), int(rng.integers(3, 12)))).astype(np.float32)
    return cv2.resize(g, (W, H), interpolation=cv2.INTER_CUBIC)


def shade_look(ids: np.ndarray, normals: np.ndarray, K: CameraIntrinsics, look: PileLook, cfg: LookConfig,
               R_cam_base: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) uint8 image of one view.

    ids: (H, W) int32 renderer ids (-1 background); normals: (H, W, 3) camera frame, towards
    the camera. Per pixel ``albedo * tex * (ambient + sum_l I_l diffuse max(0, n.l)) +
    sum_l I_l spec (n.h)^shininess * 255`` with the Blinn half vector h of light l and the
    view direction, plus uniform pixel noise.
    """
    H, W = ids.shape
    lo = min(min(look.albedo), int(ids.min(initial=-1)))
    hi = max(max(look.albedo), int(ids.max(initial=-1)))
    n_lut = hi - lo + 1
    alb = np.zeros((n_lut, 3), np.float32)
    spec = np.zeros(n_lut, np.float32)
    shin = np.ones(n_lut, np.float32)
    for k, c in look.albedo.items():
        alb[k - lo] = c
        spec[k - lo] = look.specular[k]
        shin[k - lo] = look.shininess[k]
    idx = ids - lo
    albedo = np.take(alb, idx, axis=0)
    if cfg.texture > 0:
        amp = np.float32(rng.uniform(0, cfg.texture))
        albedo *= (1.0 + amp * _smooth_field((H, W), rng))[..., None]
    n = normals.astype(np.float32)
    xu = ((np.arange(W, dtype=np.float32) - K.cx) / K.fx)[None, :]
    yv = ((np.arange(H, dtype=np.float32) - K.cy) / K.fy)[:, None]
    inv = 1.0 / np.sqrt(xu * xu + yv * yv + 1.0)
    view = np.stack(np.broadcast_arrays(-xu * inv, -yv * inv, -inv), axis=-1)  # towards the camera
    ambient = np.float32(rng.uniform(*cfg.ambient))
    diffuse = np.float32(rng.uniform(*cfg.diffuse))
    gain = np.full((H, W), ambient, np.float32)
    highlight = np.zeros((H, W), np.float32)
    sp, sh = np.take(spec, idx), np.take(shin, idx)
    n_lights = int(rng.integers(1, cfg.max_lights + 1))
    for j in range(n_lights):
        l_cam = (R_cam_base @ random_light_dir(cfg.light_cone_deg, rng)).astype(np.float32)
        inten = np.float32(1.0 if j == 0 else rng.uniform(0.2, 0.8))
        lam = np.clip(n @ l_cam, 0.0, 1.0)
        gain += diffuse * inten * lam
        h = view + l_cam
        h /= np.linalg.norm(h, axis=-1, keepdims=True)
        nh = np.clip(np.einsum("hwc,hwc->hw", n, h), 0.0, 1.0)
        highlight += inten * sp * np.power(nh, sh) * (lam > 0)
    bg = ids == -1
    gain[bg] = 1.0
    highlight[bg] = 0.0
    img = albedo * gain[..., None] + (255.0 * highlight)[..., None]
    std = rng.uniform(*cfg.noise_std)
    if std > 0:
        img += (rng.random((H, W, 3), dtype=np.float32) - np.float32(0.5)) * np.float32(std * np.sqrt(12.0))
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)

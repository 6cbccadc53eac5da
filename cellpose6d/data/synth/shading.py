"""RGB image: flat colour per surface + Lambertian shading from the ray-cast normals + noise."""
from __future__ import annotations

import numpy as np

from .config import RgbConfig


def random_light_dir(cone_deg: float, rng: np.random.Generator) -> np.ndarray:
    """Unit vector (base frame) towards a distant light, within ``cone_deg`` of +z."""
    cos_t = rng.uniform(np.cos(np.deg2rad(cone_deg)), 1.0)
    phi = rng.uniform(0, 2 * np.pi)
    s = np.sqrt(1 - cos_t ** 2)
    return np.array([s * np.cos(phi), s * np.sin(phi), cos_t])


def shade_rgb(ids: np.ndarray, normals: np.ndarray, palette: dict[int, np.ndarray], light_cam: np.ndarray,
              cfg: RgbConfig, rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) uint8 image.

    ids: (H, W) int32 renderer ids; palette: id -> (3,) float albedo in 0..255 (ids missing
    from the palette use ``cfg.background_color``); normals: (H, W, 3) camera frame, oriented
    towards the camera for front faces; light_cam: (3,) unit vector towards the light in the
    camera frame. Intensity = albedo * brightness * (ambient + diffuse * max(0, n.l)) + U with std noise_std.
    """
    lo = min(min(palette, default=-1), int(ids.min(initial=-1)))
    hi = max(max(palette, default=-1), int(ids.max(initial=-1)))
    lut = np.empty((hi - lo + 1, 3), np.float32)
    lut[:] = np.asarray(cfg.background_color, np.float32)
    for k, c in palette.items():
        lut[k - lo] = np.asarray(c, np.float32)
    albedo = np.take(lut, ids - lo, axis=0)  # 6x faster than fancy indexing
    lam = np.clip(normals.astype(np.float32) @ light_cam.astype(np.float32), 0.0, 1.0)
    gain = np.where(ids != -1, np.float32(cfg.ambient) + np.float32(cfg.diffuse) * lam, np.float32(1.0))
    b = np.float32(1.0 + rng.uniform(-cfg.brightness_jitter, cfg.brightness_jitter))
    img = albedo * (gain * b)[..., None]
    if cfg.noise_std > 0:
        # zero-mean uniform noise with std noise_std (a Gaussian draw costs 5x more here)
        a = np.float32(cfg.noise_std * np.sqrt(12.0))
        img += (rng.random(ids.shape + (3,), dtype=np.float32) - np.float32(0.5)) * a
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)

"""How a D435i turns the true scene depth into the depth image it delivers.

- Noise: stereo depth error grows with z^2: sigma = z^2 * subpixel / (f_depth * baseline), partly
  spatially correlated (block matching), as in Intel's depth-quality model.
- Invalid (0) where a D435i loses depth: the stereo-occlusion band left of foreground edges (the
  right imager cannot see there), thin objects narrower than a few depth pixels, sunlit
  saturation, closer than min-Z or farther than max-Z.
- Flying pixels: on depth edges some pixels take a depth between foreground and background.
- 1 mm units (depth_scale 0.001), aligned to the color camera.
"""

from __future__ import annotations

import cv2
import numpy as np

from ys3am_edge.config import DepthSensorConfig
from ys3am_edge.sim import noisebank


def noise_sigma(z: np.ndarray, cfg: DepthSensorConfig) -> np.ndarray:
    return z * z * (cfg.subpixel / (cfg.depth_fx_px * cfg.baseline_m))


def occlusion_band(z: np.ndarray, fx_color: float, baseline_m: float, tol_px: float = 0.5) -> np.ndarray:
    """Pixels the second imager (baseline to the right) cannot see: some pixel to their right lands
    at or left of them in its view. Row-wise reverse running minimum, exact for a rectified pair."""
    h, w = z.shape
    disparity = np.where(np.isfinite(z) & (z > 0), fx_color * baseline_m / np.where(z > 0, z, 1), 0.0)
    xr = np.arange(w, dtype=np.float32)[None, :] - disparity.astype(np.float32)
    # min over u' > u of xr(u'): reverse cumulative minimum, shifted by one column.
    rev = np.minimum.accumulate(xr[:, ::-1], axis=1)[:, ::-1]
    right_min = np.empty_like(rev)
    right_min[:, :-1] = rev[:, 1:]
    right_min[:, -1] = np.inf
    return right_min < xr - tol_px


def apply_d435i(z_true: np.ndarray, radius: np.ndarray, object_id: np.ndarray, saturated: np.ndarray,
                sunny: bool, fx_color: float, cfg: DepthSensorConfig, rng: np.random.Generator,
                depth_scale: float = 0.001, textureless: np.ndarray | None = None) -> np.ndarray:
    """uint16 depth from true z (m, inf where nothing). `radius` (m) of the thin object seen at each
    pixel (0 for soil); `object_id` (int32, -1 soil) marks object boundaries, where flying pixels
    and edge dropouts happen. `textureless` marks surfaces stereo matching mostly fails on (the
    greenhouse film): they keep depth only in scattered blotches."""
    h, w = z_true.shape
    valid = np.isfinite(z_true)
    z = np.where(valid, z_true, 0.0).astype(np.float32)
    unit = (np.float32(0.6) * noisebank.gaussian(rng, (h, w))
            + np.float32(0.8) * noisebank.gaussian(rng, (h, w), 2.0))  # unit variance: 0.36 + 0.64
    noisy = z + noise_sigma(z, cfg) * unit
    # Flying pixels on depth edges.
    kernel = np.ones((3, 3), np.uint8)
    zf = np.where(valid, z, 0).astype(np.float32)
    zmax = cv2.dilate(zf, kernel)
    zmin = cv2.erode(np.where(valid, z, 1e3).astype(np.float32), kernel)
    oid = object_id.astype(np.float32)
    boundary = cv2.dilate(oid, kernel) != cv2.erode(oid, kernel)
    edge = valid & boundary & (zmax - zmin > 0.01) & (zmin < 1e3)
    coin = noisebank.uniform(rng, (h, w))
    fly = edge & (coin < cfg.flying_pixel_prob)
    fi = np.flatnonzero(fly)
    if len(fi):
        mix = noisebank.uniform(rng, (h, w)).reshape(-1)[fi]
        noisy.reshape(-1)[fi] = zmin.reshape(-1)[fi] + mix * (zmax.reshape(-1)[fi] - zmin.reshape(-1)[fi])
    invalid = ~valid
    invalid |= occlusion_band(np.where(valid, z, np.inf), fx_color, cfg.baseline_m)
    # Thin objects: the matcher's window straddles them; the narrower, the likelier they vanish.
    ti = np.flatnonzero(radius.reshape(-1) > 0)
    if cfg.thin_px > 0 and len(ti):
        width_px = 2.0 * radius.reshape(-1)[ti] * cfg.depth_fx_px / np.maximum(z.reshape(-1)[ti], 1e-3)
        p_drop = np.clip((cfg.thin_px - width_px) / cfg.thin_px * 1.3, 0.0, 0.97)
        drop = noisebank.uniform(rng, (h, w), 2.5).reshape(-1)[ti] < p_drop
        invalid.reshape(-1)[ti[drop]] = True
    # Edge dropouts beside the flying pixels.
    invalid |= edge & ~fly & (coin > 0.75)
    if sunny and saturated.any():
        sat = cv2.dilate(saturated.astype(np.uint8), kernel, iterations=2).astype(bool)
        invalid |= sat & (noisebank.uniform(rng, (h, w), 3.0) < 0.75)
    if textureless is not None:
        invalid |= textureless & (noisebank.uniform(rng, (h, w), 6.0) < 0.85)
    invalid |= (noisy < cfg.min_z_m) | (noisy > cfg.max_z_m)
    units = np.round(noisy / depth_scale)
    units = np.where(invalid, 0, np.clip(units, 0, 65535))
    return units.astype(np.uint16)

"""Light and colour: weather presets, surface albedo patterns, shading with hard sun shadows, and
the RGB sensor (exposure, noise, sRGB encoding).

Shading is done in linear RGB; the camera response clips at 1.0, which is where sunny highlights
saturate (and where the depth model drops sunlit depth).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ys3am_edge.sim import noisebank


@dataclass(frozen=True)
class Lighting:
    weather: str
    sun_dir_w: np.ndarray  # unit vector towards the sun, world frame
    sun_rgb: np.ndarray  # irradiance of the direct sun
    sky_rgb: np.ndarray  # irradiance from the sky hemisphere
    exposure: float
    read_noise: float  # sensor noise, in linear units at the output
    shot_noise: float
    hard_shadows: bool


def make_lighting(weather: str, rng: np.random.Generator) -> Lighting:
    az = rng.uniform(0, 2 * np.pi)
    if weather == "sunny":
        el = np.deg2rad(rng.uniform(28, 65))
        sun = np.array([1.0, 0.96, 0.88]) * rng.uniform(2.6, 3.4)
        sky = np.array([0.55, 0.62, 0.78]) * rng.uniform(0.5, 0.7)
        exposure, read, shot, hard = rng.uniform(0.5, 0.62), 0.004, 0.006, True
    elif weather == "cloudy":
        el = np.deg2rad(rng.uniform(35, 80))
        sun = np.array([1.0, 1.0, 1.0]) * rng.uniform(0.15, 0.35)
        sky = np.array([0.92, 0.95, 1.0]) * rng.uniform(1.1, 1.4)
        exposure, read, shot, hard = rng.uniform(0.95, 1.15), 0.006, 0.008, False
    elif weather == "low-light":
        el = np.deg2rad(rng.uniform(3, 14))
        sun = np.array([1.0, 0.72, 0.45]) * rng.uniform(0.35, 0.7)
        sky = np.array([0.35, 0.4, 0.55]) * rng.uniform(0.25, 0.4)
        # The camera's auto-exposure lifts the scene part way, at the price of visible noise.
        exposure, read, shot, hard = rng.uniform(1.8, 2.6), 0.02, 0.025, True
    else:
        raise ValueError(f"unknown weather {weather!r}")
    sun_dir = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return Lighting(weather, sun_dir, sun, sky, float(exposure), read, shot, hard)


def spear_albedo(base: np.ndarray, s: np.ndarray, theta: np.ndarray, head_start: np.ndarray,
                 length: np.ndarray, phase: np.ndarray, purple: np.ndarray) -> np.ndarray:
    """Albedo of spear surface points from arc length s (m) and angle theta around the axis.

    Pale, sometimes purple-tinged near the soil; faint longitudinal ribs; a few small triangular
    bracts along the stem; the head covered in overlapping bract scales, tinged purple.
    """
    col = base.copy()
    rib = 1.0 + 0.05 * np.sin(theta * 9.0 + phase)
    col *= rib[:, None]
    # Near the soil the stem is paler and often purple.
    low = np.clip(1.0 - s / 0.03, 0.0, 1.0)[:, None]
    pale = np.array([0.32, 0.3, 0.22]) * (1 - purple[:, None] * 0.5) + np.array([0.25, 0.12, 0.2]) * \
        (purple[:, None] * 0.5)
    col = col * (1 - 0.7 * low) + pale * 0.7 * low
    # Small triangular bracts every ~5 cm along the stem.
    pitch = 0.05
    k = np.floor(s / pitch)
    v = s / pitch - k  # 0..1 within a bract row
    ang = np.mod(theta - phase - k * 2.4, 2 * np.pi) - np.pi
    tri = (v > 0.82) & (np.abs(ang) < (1.0 - v) * 6.0 + 0.05) & (s < head_start) & (s > 0.02)
    col[tri] *= np.array([0.75, 0.7, 0.7])
    # The head: rows of scales, staggered, with darker rims and a purple tinge towards the tip.
    head = s >= head_start
    if head.any():
        hs = s[head] - head_start[head]
        row_pitch = 0.0045
        row = np.floor(hs / row_pitch)
        vv = hs / row_pitch - row
        uu = np.mod(theta[head] * 5 / (2 * np.pi) + 0.5 * row + phase[head], 1.0)
        edge = np.abs(vv - (1.0 - 2.0 * np.abs(uu - 0.5))) < 0.16
        hcol = col[head] * 1.08
        tipness = np.clip(hs / np.maximum(length[head] - head_start[head], 1e-3), 0, 1)[:, None]
        tint = np.array([0.2, 0.12, 0.14])
        mix = (0.25 + 0.45 * purple[head][:, None]) * tipness
        hcol = hcol * (1 - mix) + tint * mix
        hcol[edge] *= 0.62
        col[head] = hcol
    return col


def irradiance(normal: np.ndarray, shadow: np.ndarray, light: Lighting) -> np.ndarray:
    """Diffuse light (N,3) falling on surfaces with world unit normals: sky plus unshadowed sun."""
    f32 = np.float32
    ndl = np.maximum(normal @ light.sun_dir_w.astype(f32), f32(0.0))
    sky_term = f32(0.55) + f32(0.45) * normal[:, 2]
    return sky_term[:, None] * light.sky_rgb.astype(f32) + (shadow * ndl)[:, None] * light.sun_rgb.astype(f32)


def shade(albedo: np.ndarray, normal: np.ndarray, gloss: np.ndarray, shadow: np.ndarray, light: Lighting,
          points: np.ndarray, camera: np.ndarray) -> np.ndarray:
    """Linear radiance (N,3) of world points with world unit normals, seen from `camera`."""
    f32 = np.float32
    sun = light.sun_dir_w.astype(f32)
    rad = albedo * irradiance(normal, shadow, light)
    g = np.flatnonzero(gloss > 0)
    if len(g):
        ng = normal[g]
        vg = camera.astype(f32) - points[g]
        vg /= np.sqrt(np.einsum("ij,ij->i", vg, vg))[:, None] + f32(1e-9)
        half = vg + sun[None, :]
        half /= np.sqrt(np.einsum("ij,ij->i", half, half))[:, None] + f32(1e-9)
        spec = np.clip(np.einsum("ij,ij->i", ng, half), f32(0.0), f32(1.0))
        spec *= spec
        spec *= spec
        spec *= spec
        spec *= spec  # ^16
        spec = spec * spec * spec  # ^48
        # A broad sheen helps waxy stems read as round even in flat light.
        sheen = np.clip(np.einsum("ij,ij->i", ng, vg), f32(0.0), f32(1.0)) ** 4
        rad[g] += (gloss[g] * spec * shadow[g] * f32(0.35))[:, None] * light.sun_rgb.astype(f32) + \
            (gloss[g] * f32(0.08) * sheen)[:, None] * light.sky_rgb.astype(f32)
    return rad


_SRGB_LUT = np.round(255.0 * np.where(np.linspace(0, 1, 4096) <= 0.0031308, 12.92 * np.linspace(0, 1, 4096),
                                      1.055 * np.linspace(0, 1, 4096) ** (1 / 2.4) - 0.055)).astype(np.uint8)
_VIGNETTE: dict[tuple[int, int], np.ndarray] = {}


def _vignette(h: int, w: int) -> np.ndarray:
    if (h, w) not in _VIGNETTE:
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        rr = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / (0.25 * (w * w + h * h))
        _VIGNETTE[(h, w)] = (1.0 - 0.18 * rr)[..., None].astype(np.float32)
    return _VIGNETTE[(h, w)]


def sensor(radiance: np.ndarray, light: Lighting, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The RGB camera: exposure, optics blur, vignetting, noise, clipping, sRGB. Returns (uint8 RGB,
    saturated mask)."""
    h, w, _ = radiance.shape
    x = cv2.GaussianBlur(radiance.astype(np.float32) * np.float32(light.exposure), (0, 0), 0.6)
    x *= _vignette(h, w)
    saturated = np.maximum(np.maximum(x[..., 0], x[..., 1]), x[..., 2]) >= 1.0
    sigma = np.sqrt(np.float32(light.read_noise ** 2) + np.float32(light.shot_noise ** 2) * np.clip(x, 0, 1))
    x += sigma * noisebank.gaussian(rng, x.shape)
    idx = (np.clip(x, 0.0, 1.0) * np.float32(4095.0) + np.float32(0.5)).astype(np.uint16)
    return _SRGB_LUT[idx], saturated

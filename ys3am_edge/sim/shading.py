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
                 length: np.ndarray, phase: np.ndarray, purple: np.ndarray, pale: np.ndarray | None = None,
                 bract_pitch: np.ndarray | None = None, white: np.ndarray | None = None) -> np.ndarray:
    """Albedo of spear surface points from arc length s (m) and angle theta around the axis.

    Ribs and fine striation along the stem; a gradient from green to white or purple over the
    lowest `pale` metres; triangular bract scales every `bract_pitch` along the stem (purplish,
    darker rims); the head covered in overlapping bract scales, tinged purple.
    """
    n = len(s)
    pale = np.full(n, 0.03, np.float32) if pale is None else pale
    bract_pitch = np.full(n, 0.05, np.float32) if bract_pitch is None else bract_pitch
    white = np.zeros(n, np.float32) if white is None else white
    col = base.copy()
    rib = 1.0 + 0.05 * np.sin(theta * 9.0 + phase) + 0.025 * np.sin(theta * 23.0 + 2.0 * phase)
    col *= rib[:, None]
    # Greener and a little darker up the stem, paler towards the soil: white, or purple.
    up = np.clip(s / np.maximum(length, 1e-3), 0.0, 1.0)
    col *= (0.9 + 0.12 * up)[:, None]
    low = np.clip(1.0 - s / np.maximum(pale, 1e-3), 0.0, 1.0)[:, None] ** 0.8
    whitish = np.array([0.34, 0.32, 0.22]) + np.array([0.12, 0.12, 0.1]) * white[:, None]
    pale_rgb = whitish * (1 - purple[:, None] * 0.55) + np.array([0.27, 0.12, 0.2]) * (purple[:, None] * 0.55)
    col = col * (1 - 0.75 * low) + pale_rgb * 0.75 * low
    # Triangular bracts along the stem, one row every bract_pitch, turning about the stem.
    k = np.floor(s / bract_pitch)
    v = s / bract_pitch - k  # 0..1 within a bract row
    ang = np.mod(theta - phase - k * 2.4, 2 * np.pi) - np.pi
    half_w = (1.0 - v) * 4.0 + 0.05
    tri = (v > 0.75) & (np.abs(ang) < half_w) & (s < head_start) & (s > 0.012)
    if tri.any():
        rim = tri & (np.abs(ang) > 0.7 * half_w)
        tint = np.array([0.92, 0.78, 0.86]) * (1 - purple[:, None] * 0.3) + \
            np.array([0.95, 0.6, 0.85]) * (purple[:, None] * 0.3)
        col[tri] *= tint[tri]
        col[rim] *= 0.7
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


def stalk_albedo(base: np.ndarray, s: np.ndarray, theta: np.ndarray, top: np.ndarray, fade: np.ndarray,
                 phase: np.ndarray, pitch: np.ndarray, purple: np.ndarray) -> np.ndarray:
    """A mother stalk's main stem: spear-like near the soil (ribbed, bract scales, a pale foot),
    turning to the plant's top colour (brownish-green, straw) above `fade` metres."""
    w = np.clip((s - 0.5 * fade) / np.maximum(fade, 1e-3), 0.0, 1.0)[:, None]
    col = base * (1 - w) + top * w
    col = col * (1.0 + 0.06 * np.sin(theta * 9.0 + phase))[:, None]
    low = np.clip(1.0 - s / 0.02, 0.0, 1.0)[:, None]
    col = col * (1 - 0.6 * low) + (np.array([0.3, 0.28, 0.2]) * (1 - purple[:, None]) +
                                   np.array([0.25, 0.12, 0.18]) * purple[:, None]) * 0.6 * low
    k = np.floor(s / pitch)
    v = s / pitch - k
    ang = np.mod(theta - phase - k * 2.4, 2 * np.pi) - np.pi
    tri = (v > 0.72) & (np.abs(ang) < (1.0 - v) * 4.5 + 0.05) & (s > 0.01)
    col[tri] *= np.array([0.72, 0.62, 0.55])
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
        nv = np.clip(np.einsum("ij,ij->i", ng, vg), f32(0.0), f32(1.0))
        sheen = nv ** 4
        # Backlight: a waxy surface seen at grazing angles with the sun behind it lights up at its
        # rims (Fresnel), so a spear against a low sun shows a bright outline.
        graze = (f32(1.0) - nv) ** 4
        behind = np.clip(ng @ sun, f32(0.0), f32(1.0)) * np.clip(-(vg @ sun), f32(0.0), f32(1.0))
        rad[g] += (gloss[g] * (spec * f32(0.35) + graze * behind * f32(0.5)) * shadow[g])[:, None] * \
            light.sun_rgb.astype(f32) + (gloss[g] * (f32(0.08) * sheen + f32(0.1) * graze))[:, None] * \
            light.sky_rgb.astype(f32)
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
    peak = np.maximum(np.maximum(x[..., 0], x[..., 1]), x[..., 2])
    excess = np.maximum(peak - np.float32(1.0), np.float32(0.0))
    if float(excess.mean()) > 1e-4:
        # Over-exposure blooms: light scattered in the lens and sensor spreads round whatever
        # clips (a bright sky, the sun), washing out the edges of dark things in front of it.
        small = cv2.resize(np.minimum(excess, np.float32(30.0)), (max(w // 4, 1), max(h // 4, 1)),
                           interpolation=cv2.INTER_AREA)
        glare = cv2.GaussianBlur(small, (0, 0), 2.0) * np.float32(0.3) + \
            cv2.GaussianBlur(small, (0, 0), 10.0) * np.float32(0.35)
        glare = cv2.resize(glare, (w, h), interpolation=cv2.INTER_LINEAR) + np.float32(0.03) * excess.mean()
        x += glare[..., None] * np.array([1.0, 0.97, 0.92], np.float32)
        peak = np.maximum(np.maximum(x[..., 0], x[..., 1]), x[..., 2])
    saturated = peak >= 1.0
    sigma = np.sqrt(np.float32(light.read_noise ** 2) + np.float32(light.shot_noise ** 2) * np.clip(x, 0, 1))
    x += sigma * noisebank.gaussian(rng, x.shape)
    idx = (np.clip(x, 0.0, 1.0) * np.float32(4095.0) + np.float32(0.5)).astype(np.uint16)
    return _SRGB_LUT[idx], saturated

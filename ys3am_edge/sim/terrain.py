"""The soil ridge: an analytic ridge profile plus a detail heightfield (undulation, roughness, clods,
stones) with its albedo, and the ray-heightfield intersection that renders it.

The ridge top is the plane z = 0 of the world frame (the truth soil plane); clods, stones and
roughness sit on it. Heights and albedo are sampled with `cv2.remap`, the same sampler for the
rendered surface and for the spear base points, so a base lies exactly on the rendered soil.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np


@dataclass
class Terrain:
    grid: np.ndarray  # (N,N,3) float32: height (ridge + detail), d/dx, d/dy (world metres)
    height: np.ndarray  # (N,N) float32: the height channel alone
    albedo: np.ndarray  # (N/2,N/2,3) float32 linear RGB at twice the cell, ambient occlusion folded in
    grain_offset: tuple[float, float]  # where this terrain's 1 mm grain starts in the shared tile
    half: float  # the grids span [-half, half] in x and y
    cell: float  # height grid spacing, m
    z_max: float  # no surface point is higher than this
    slope_max: float  # no slope of the surface is steeper than this (|grad h|)

    # -- sampling ------------------------------------------------------------------------------
    def _maps(self, x: np.ndarray, y: np.ndarray, cell: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        inv = np.float32(1.0 / (cell or self.cell))
        mx = ((x + self.half) * inv).astype(np.float32)
        my = ((y + self.half) * inv).astype(np.float32)
        return mx, my

    def sample(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Height and gradient (h, dh/dx, dh/dy) at world (x, y), any array shape.

        Outside the grid it is mirrored: along the ridge that continues the ridge profile exactly,
        across it the flat furrow floor; the detail repeats mirrored, which nobody sees at 1 m.
        """
        x = np.asarray(x, np.float32)
        y = np.asarray(y, np.float32)
        shape = x.shape
        mx, my = self._maps(_as_map(x), _as_map(y))
        g = _remap(self.grid, mx, my).reshape(-1, 3)[: x.size]
        # In the mirrored copy next to the grid the slope across the mirror changes sign (the view
        # never reaches the copy after that, three half-widths out).
        half = np.float32(self.half)
        gx = g[:, 1].reshape(shape)
        gy = g[:, 2].reshape(shape)
        return (g[:, 0].reshape(shape), np.where(np.abs(x) > half, -gx, gx),
                np.where(np.abs(y) > half, -gy, gy))

    def sample_height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Height only (one channel: a third of the work of `sample`), same sampler."""
        x = np.asarray(x, np.float32)
        y = np.asarray(y, np.float32)
        mx, my = self._maps(_as_map(x), _as_map(y))
        out = cv2.remap(self.height, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        return out.reshape(-1)[: x.size].reshape(x.shape)

    def albedo_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Linear RGB albedo (N,3) at world (x, y), fine grain included."""
        n = np.size(x)
        x, y = _as_map(np.asarray(x, np.float32)), _as_map(np.asarray(y, np.float32))
        mx, my = self._maps(x, y, 2 * self.cell)
        base = _remap(self.albedo, mx, my)
        fx = x * np.float32(1000.0) + np.float32(self.grain_offset[0])
        fy = y * np.float32(1000.0) + np.float32(self.grain_offset[1])
        grain = cv2.remap(_grain_tile(), fx, fy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        return (base * grain[..., None]).reshape(-1, 3)[:n]

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ray parameter t where origin + t dirs meets the soil (inf for rays that do not go down),
        and the soil's unit normal at every second pixel (world frame, (H/2)x(W/2)x3): shading of
        the soil is done at half resolution.

        Safe steps first: from where the ray crosses z_max, advance by f / (|dz| + slope_max |dxy|)
        with f the height of the ray above the soil. The soil cannot rise faster than slope_max, so
        the ray never passes through it and converges on the first surface it meets. This runs on
        a quarter-resolution grid of rays; Newton steps then polish at quarter and half resolution,
        the result is upsampled, pixels whose last Newton step was over 3 mm get two full-resolution
        Newton steps, and those still moving (silhouettes of clods, where the upsampled start was
        on the wrong surface) are marched again from in front of the nearest surface.
        """
        dz = dirs[..., 2]
        down = dz < -1e-3
        safe_dz = np.where(down, dz, -1e-3).astype(np.float32)
        t_top = np.maximum((self.z_max - origin[2]) / safe_dz, 0.0).astype(np.float32)
        h, w = dz.shape
        t = self._march(origin, dirs[::4, ::4], t_top[::4, ::4].copy(), 24)
        t, _, _ = self._newton(origin, dirs[::4, ::4], t, 3)
        # Nearest surface in each 3x3 neighbourhood: a start in front of the surface for re-marching.
        t_near = cv2.resize(cv2.erode(t, np.ones((3, 3), np.uint8)), (w, h), interpolation=cv2.INTER_NEAREST)
        size = (len(range(0, w, 2)), len(range(0, h, 2)))
        t = np.maximum(cv2.resize(t, size, interpolation=cv2.INTER_LINEAR), t_top[::2, ::2])
        t, (hx, hy), last = self._newton(origin, dirs[::2, ::2], t, 2)
        # Full resolution by bilinear upsampling: on smooth soil that is within a few micrometres;
        # where the last Newton step was large the pixel is near a clod's silhouette and is
        # marched again at full resolution.
        n_half = np.stack([-hx, -hy, np.ones_like(hx)], axis=-1)
        n_half /= np.sqrt(hx * hx + hy * hy + np.float32(1.0))[..., None]
        t = np.maximum(cv2.resize(t, (w, h), interpolation=cv2.INTER_LINEAR), t_top)
        last = cv2.resize(np.abs(last), (w, h), interpolation=cv2.INTER_NEAREST)
        bad = np.flatnonzero((last > 3e-3).reshape(-1) & down.reshape(-1))
        if len(bad):  # Newton at full resolution first: enough where the soil is merely rough
            tb, _, step = self._newton(origin, dirs.reshape(-1, 3)[bad][None], t.reshape(-1)[bad][None], 2)
            t.reshape(-1)[bad] = tb[0]
            bad = bad[np.abs(step[0]) > 1e-3]
        if len(bad):  # still moving: a clod's silhouette, where the start was on the wrong surface
            d_bad = dirs.reshape(-1, 3)[bad][None]
            start = np.maximum(t_near.reshape(-1)[bad] - np.float32(0.01), t_top.reshape(-1)[bad])[None]
            x0 = origin[0] + start * d_bad[..., 0]
            y0 = origin[1] + start * d_bad[..., 1]
            above = origin[2] + start * d_bad[..., 2] >= self.sample_height(x0, y0)
            start = np.where(above, start, t_top.reshape(-1)[bad][None]).astype(np.float32)
            tb = self._march(origin, d_bad, start, 25)
            tb, _, _ = self._newton(origin, d_bad, tb, 2)
            t.reshape(-1)[bad] = tb[0]
        return np.where(down, t, np.inf).astype(np.float32), n_half

    def _march(self, origin, dirs, t, iterations):
        ox, oy, oz = (np.float32(c) for c in origin)
        dx, dy, dz = dirs[..., 0], dirs[..., 1], dirs[..., 2]
        rate = np.abs(dz) + np.float32(self.slope_max) * np.sqrt(dx * dx + dy * dy)
        for _ in range(iterations):
            h = self.sample_height(ox + t * dx, oy + t * dy)
            t = t + np.maximum(oz + t * dz - h, np.float32(0.0)) / rate
        return t

    def _newton(self, origin, dirs, t, iterations):
        """Newton steps on f(t), each clamped to 2 cm along the ray. Returns t, the gradient at the
        last sample and the last step taken (large where the start was not near a root)."""
        ox, oy, oz = (np.float32(c) for c in origin)
        dx, dy, dz = dirs[..., 0], dirs[..., 1], dirs[..., 2]
        for _ in range(iterations):
            h, hx, hy = self.sample(ox + t * dx, oy + t * dy)
            f = oz + t * dz - h
            fp = np.minimum(dz - hx * dx - hy * dy, -0.05 * np.abs(dz) - 1e-4)
            step = np.clip(f / fp, np.float32(-0.02), np.float32(0.02))
            t = np.maximum(t - step, 0.0).astype(np.float32)
        return t, (hx, hy), step


def _as_map(a: np.ndarray) -> np.ndarray:
    """cv2.remap takes maps under 32767 on a side: images stay as they are, anything else is laid
    out in rows of 1024 (padded)."""
    if a.ndim == 2 and max(a.shape) < 32767:
        return a
    flat = a.reshape(-1)
    pad = (-len(flat)) % 1024
    return np.concatenate([flat, np.zeros(pad, np.float32)]).reshape(-1, 1024)


def _remap(img: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    out = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return out.reshape(mx.shape + (img.shape[2],))


def ridge_profile(y: np.ndarray, top_half_width: float, shoulder: float, height: float) -> np.ndarray:
    """Flat top for |y| <= top_half_width, a raised-cosine shoulder, then the furrow floor."""
    s = np.clip((np.abs(y) - top_half_width) / shoulder, 0.0, 1.0)
    return -height * 0.5 * (1.0 - np.cos(np.pi * s))


def _smooth_noise(rng: np.random.Generator, n: int, coarse: int) -> np.ndarray:
    """Band-limited noise, unit standard deviation, on an n x n grid from a coarse x coarse lattice."""
    lattice = rng.standard_normal((coarse, coarse)).astype(np.float32)
    out = cv2.resize(lattice, (n, n), interpolation=cv2.INTER_CUBIC)
    return out / max(float(out.std()), 1e-6)


@lru_cache(maxsize=1)
def _grain_tile() -> np.ndarray:
    """Tileable soil grain (1 mm texels) shared by all terrains; each terrain samples it at its own
    offset. Fixed seed: drawing it per frame would cost more than it adds."""
    rng = np.random.default_rng(0x5011)
    tile = 512
    fine = 1.0 + 0.10 * _smooth_noise(rng, tile, 128) + 0.07 * _smooth_noise(rng, tile, 256)
    fine[rng.random((tile, tile)) < 0.01] *= 1.6
    return cv2.GaussianBlur(fine.astype(np.float32), (3, 3), 0)


def make_terrain(rng: np.random.Generator, keep_clear: np.ndarray, half: float = 0.6,
                 cell: float = 0.0025) -> Terrain:
    """A random ridge. `keep_clear` (K,2) are spear base points no clod or stone may cover."""
    n = int(round(2 * half / cell))
    f32 = np.float32
    height = (f32(0.004) * _smooth_noise(rng, n, 7) + f32(0.0012) * _smooth_noise(rng, n, 120)
              + f32(0.0004) * _smooth_noise(rng, n, 300))
    clod = np.zeros((n, n), f32)  # how much clod darkening, 0..1
    stone = np.zeros((n, n), f32)  # 1 where a stone shows
    stone_grey = np.zeros((n, n), f32)  # its grey level
    keep_clear = np.asarray(keep_clear, float).reshape(-1, 2)

    def window(cx, cy, rad):
        i0, i1 = int(max((cx - rad + half) / cell, 0)), int(min((cx + rad + half) / cell + 1, n))
        j0, j1 = int(max((cy - rad + half) / cell, 0)), int(min((cy + rad + half) / cell + 1, n))
        return (slice(j0, j1), slice(i0, i1)) if i1 > i0 and j1 > j0 else None

    def ellipse_q(win, cx, cy, rx, ry, angle):
        xs = np.arange(win[1].start, win[1].stop, dtype=f32) * f32(cell) - f32(half + cx)
        ys = np.arange(win[0].start, win[0].stop, dtype=f32) * f32(cell) - f32(half + cy)
        X, Y = np.meshgrid(xs, ys)
        ca, sa = f32(np.cos(angle)), f32(np.sin(angle))
        return ((X * ca + Y * sa) / f32(rx)) ** 2 + ((-X * sa + Y * ca) / f32(ry)) ** 2

    def clear_of_bases(cx, cy, r):
        return len(keep_clear) == 0 or bool(
            np.all(np.hypot(keep_clear[:, 0] - cx, keep_clear[:, 1] - cy) > r * 1.3 + 0.012))

    # Clods: soft lumps of soil piled on the surface, darker than the loose soil.
    for _ in range(int(rng.integers(12, 40))):
        cx, cy, rx = rng.uniform(-0.35, 0.35), rng.uniform(-0.25, 0.25), rng.uniform(0.008, 0.035)
        ry, ang, h0 = rx * rng.uniform(0.6, 1.0), rng.uniform(0, np.pi), rx * rng.uniform(0.4, 0.8)
        win = window(cx, cy, rx * 2.2)
        if win is None or not clear_of_bases(cx, cy, rx * 1.5):
            continue
        bump = np.exp(f32(-1.5) * ellipse_q(win, cx, cy, rx, ry, ang))
        height[win] += f32(h0) * bump
        clod[win] = np.maximum(clod[win], bump)
    # Stones: hard, rounder, grey-beige; they poke out of the soil.
    for _ in range(int(rng.integers(4, 16))):
        cx, cy, rx = rng.uniform(-0.35, 0.35), rng.uniform(-0.25, 0.25), rng.uniform(0.005, 0.022)
        ry, ang, h0 = rx * rng.uniform(0.55, 1.0), rng.uniform(0, np.pi), rx * rng.uniform(0.4, 0.7)
        win = window(cx, cy, rx * 1.1)
        if win is None or not clear_of_bases(cx, cy, rx):
            continue
        cap = np.sqrt(np.clip(f32(1.0) - ellipse_q(win, cx, cy, rx, ry, ang), 0.0, 1.0)) * f32(h0)
        shows = cap > height[win]
        height[win] = np.maximum(height[win], cap)
        stone[win] = np.where(shows, f32(1.0), stone[win])
        stone_grey[win] = np.where(shows, f32(rng.uniform(0.16, 0.3)), stone_grey[win])
    # Ambient occlusion: hollows next to lumps see less sky.
    ao = np.clip(1.0 - 60.0 * np.maximum(cv2.GaussianBlur(height, (0, 0), 4.0) - height, 0.0), 0.55, 1.0)

    # Albedo at twice the cell (the 1 mm grain tile adds the fine detail).
    na = n // 2
    small = (na, na)
    moisture = np.clip(0.5 + 0.5 * _smooth_noise(rng, na, 6), 0, 1)
    mul = (1.0 + 0.18 * _smooth_noise(rng, na, 12) + 0.08 * _smooth_noise(rng, na, 90))
    mul *= cv2.resize(ao.astype(f32), small, interpolation=cv2.INTER_AREA)
    mul *= 1.0 - 0.25 * cv2.resize(clod, small, interpolation=cv2.INTER_AREA)
    dry = np.array([0.30, 0.22, 0.13], f32) + rng.uniform(-0.03, 0.03, 3).astype(f32)
    wet = np.array([0.14, 0.095, 0.055], f32)
    albedo = wet + (dry - wet) * (1.0 - moisture)[..., None]
    albedo *= mul[..., None]
    cover = cv2.resize(stone, small, interpolation=cv2.INTER_AREA)
    shows = cover > 0
    grey = cv2.resize(stone_grey, small, interpolation=cv2.INTER_AREA)[shows] / cover[shows]
    stone_rgb = grey[:, None] * np.array([1.0, 0.95, 0.85], f32) * \
        cv2.resize(ao.astype(f32), small, interpolation=cv2.INTER_AREA)[shows][:, None]
    albedo[shows] += (stone_rgb - albedo[shows]) * cover[shows][:, None]
    # Straw and dead leaves: thin light streaks.
    straw = np.zeros(small, f32)
    for _ in range(int(rng.integers(10, 40))):
        x0, y0 = rng.uniform(0, na, 2)
        ang, ln = rng.uniform(0, np.pi), rng.uniform(3, 15)
        cv2.line(straw, (int(x0), int(y0)), (int(x0 + ln * np.cos(ang)), int(y0 + ln * np.sin(ang))),
                 float(rng.uniform(0.5, 1.0)), 1, cv2.LINE_AA)
    sel = straw > 0
    albedo[sel] += (np.array([0.55, 0.45, 0.28], f32) - albedo[sel]) * straw[sel][:, None]

    ys = np.arange(n, dtype=f32) * f32(cell) - f32(half)
    height += ridge_profile(ys, float(rng.uniform(0.16, 0.28)), float(rng.uniform(0.12, 0.2)),
                            float(rng.uniform(0.15, 0.2))).astype(f32)[:, None]
    gy, gx = np.gradient(height, cell)
    grid = cv2.merge([height, gx.astype(f32), gy.astype(f32)])
    return Terrain(grid=grid, height=np.ascontiguousarray(height), albedo=np.ascontiguousarray(albedo, f32),
                   grain_offset=(float(rng.uniform(0, 512)), float(rng.uniform(0, 512))), half=half, cell=cell,
                   z_max=float(height.max()) + 0.002,
                   slope_max=float(np.sqrt(gx.astype(f32) ** 2 + gy.astype(f32) ** 2).max()) * 1.05 + 0.05)

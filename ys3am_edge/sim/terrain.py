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
    albedo_far: np.ndarray | None = None  # the albedo blurred for distant soil (same grid as albedo)
    far_mod: np.ndarray | None = None  # brightness patches outside the grid (10 cm cells, tiled)
    soil: dict | None = None  # what kind of soil was drawn (for the truth)
    # Beyond the detailed grid (max(|x|, |y|) from FAR_R0 to FAR_R1 and on) the surface blends
    # into a coarser tiled grid: the same ridge profile with its own detail, so the mirrored copies
    # of the grid's detail do not repeat across a low view.
    far: np.ndarray | None = None  # (M,M,3) float32: far height (ridge + detail), d/dx, d/dy (tiled)
    far_height: np.ndarray | None = None  # its height channel alone
    far_cell: float = 0.02

    FAR_R0 = 0.45
    FAR_R1 = 0.6

    # -- sampling ------------------------------------------------------------------------------
    def _maps(self, x: np.ndarray, y: np.ndarray, cell: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        inv = np.float32(1.0 / (cell or self.cell))
        n = int(round(2 * self.half * inv))
        mx = ((x + self.half) * inv).astype(np.float32)
        my = ((y + self.half) * inv).astype(np.float32)
        return _reflect(mx, n), _reflect(my, n)

    def sample(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Height and gradient (h, dh/dx, dh/dy) at world (x, y), any array shape.

        Outside the grid it is mirrored: along the ridge that continues the ridge profile exactly,
        across it the flat furrow floor and the next ridge. With a far layer (low views), from
        max(|x|, |y|) = FAR_R0 to FAR_R1 the surface blends into the far grid (ridge profile plus
        coarser tiled detail), so the mirrored detail does not repeat across the view.
        """
        x = np.asarray(x, np.float32)
        y = np.asarray(y, np.float32)
        shape = x.shape
        xf, yf = x.reshape(-1), y.reshape(-1)
        inner, ramp, outer = self._zones(xf, yf)
        if isinstance(inner, slice):
            g = self._near3(xf, yf)
        elif isinstance(outer, slice):
            g = self._far3(xf, yf)
        else:
            g = np.empty((xf.size, 3), np.float32)
            g[inner] = self._near3(xf[inner], yf[inner])
            g[outer] = self._far3(xf[outer], yf[outer])
            if len(ramp):
                xs, ys = xf[ramp], yf[ramp]
                near, far = self._near3(xs, ys), self._far3(xs, ys)
                w, wx, wy = self._far_weight(xs, ys)
                diff = far[:, 0] - near[:, 0]
                blend = near + (far - near) * w[:, None]
                blend[:, 1] += wx * diff
                blend[:, 2] += wy * diff
                g[ramp] = blend
        return g[:, 0].reshape(shape), g[:, 1].reshape(shape), g[:, 2].reshape(shape)

    def sample_height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Height only (one channel: a third of the work of `sample`), same sampler."""
        x = np.asarray(x, np.float32)
        y = np.asarray(y, np.float32)
        xf, yf = x.reshape(-1), y.reshape(-1)
        inner, ramp, outer = self._zones(xf, yf)
        if isinstance(inner, slice):
            return self._near1(xf, yf).reshape(x.shape)
        if isinstance(outer, slice):
            return self._far1(xf, yf).reshape(x.shape)
        out = np.empty(xf.size, np.float32)
        out[inner] = self._near1(xf[inner], yf[inner])
        out[outer] = self._far1(xf[outer], yf[outer])
        if len(ramp):
            xs, ys = xf[ramp], yf[ramp]
            near = self._near1(xs, ys)
            w, _, _ = self._far_weight(xs, ys)
            out[ramp] = near + (self._far1(xs, ys) - near) * w
        return out.reshape(x.shape)

    def _zones(self, x: np.ndarray, y: np.ndarray):
        """Points on the grid alone, in the blend ramp, and on the far grid alone; a slice stands
        for all points (always the grid when there is no far layer)."""
        if self.far is None or x.size == 0:
            return slice(None), (), ()
        e = np.maximum(np.abs(x), np.abs(y))
        lo, hi = np.float32(self.FAR_R0), np.float32(self.FAR_R1)
        if not float(e.max()) > lo:
            return slice(None), (), ()
        if float(e.min()) >= hi:
            return (), (), slice(None)
        return np.flatnonzero(e <= lo), np.flatnonzero((e > lo) & (e < hi)), np.flatnonzero(~(e < hi))

    def _near3(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        if x.size == 0:
            return np.zeros((0, 3), np.float32)
        mx, my = self._maps(_as_map(x), _as_map(y))
        g = _remap(self.grid, mx, my).reshape(-1, 3)[: x.size]
        # In every other mirrored copy of the grid the slope across the mirror changes sign.
        for k, c in ((1, x), (2, y)):
            flip = self._flipped(c)
            if flip.any():
                g[flip, k] = -g[flip, k]
        return g

    def _near1(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        if x.size == 0:
            return np.zeros(0, np.float32)
        mx, my = self._maps(_as_map(x), _as_map(y))
        out = cv2.remap(self.height, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        return out.reshape(-1)[: x.size]

    def _far_maps(self, x, y):
        m = self.far.shape[0]
        inv = np.float32(1.0 / self.far_cell)
        off = np.float32(0.5 * m)
        return _as_map(_wrap(x * inv + off, m)), _as_map(_wrap(y * inv + off, m))

    def _far3(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        if x.size == 0:
            return np.zeros((0, 3), np.float32)
        mx, my = self._far_maps(x, y)
        return cv2.remap(self.far, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP).reshape(-1, 3)[: x.size]

    def _far1(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        if x.size == 0:
            return np.zeros(0, np.float32)
        mx, my = self._far_maps(x, y)
        out = cv2.remap(self.far_height, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        return out.reshape(-1)[: x.size]

    def _far_weight(self, x: np.ndarray, y: np.ndarray):
        f32 = np.float32
        inv = f32(1.0 / (self.FAR_R1 - self.FAR_R0))
        ax, ay = np.abs(x), np.abs(y)
        e = np.maximum(ax, ay)
        w = np.clip((e - f32(self.FAR_R0)) * inv, f32(0.0), f32(1.0))
        ramp = (w > 0) & (w < 1)
        wx = np.where(ramp & (ax >= ay), np.sign(x) * inv, f32(0.0)).astype(f32)
        wy = np.where(ramp & (ay > ax), np.sign(y) * inv, f32(0.0)).astype(f32)
        return w, wx, wy

    def _flipped(self, c: np.ndarray) -> np.ndarray:
        half = np.float32(self.half)
        if not float(np.max(np.abs(c), initial=0.0)) > self.half:
            return np.zeros(c.shape, bool)
        k = np.floor(np.clip(c, -1e6, 1e6) / (np.float32(2.0) * half) + np.float32(0.5))
        return (k.astype(np.int64) % 2) != 0

    def albedo_at(self, x: np.ndarray, y: np.ndarray, footprint: np.ndarray | None = None) -> np.ndarray:
        """Linear RGB albedo (N,3) at world (x, y), fine grain included. With `footprint` (metres
        of soil one pixel covers, same shape) distant soil is filtered instead of aliasing: the
        grain fades and a blurred albedo takes over."""
        n = np.size(x)
        x, y = _as_map(np.asarray(x, np.float32)), _as_map(np.asarray(y, np.float32))
        mx, my = self._maps(x, y, 2 * self.cell)
        base = _remap(self.albedo, mx, my)
        fx = x * np.float32(1000.0) + np.float32(self.grain_offset[0])
        fy = y * np.float32(1000.0) + np.float32(self.grain_offset[1])
        grain = cv2.remap(_grain_tile(), _wrap(fx, 512), _wrap(fy, 512), cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        if footprint is not None and self.albedo_far is not None:
            fp = _as_map(np.asarray(footprint, np.float32))
            far = np.clip((fp - np.float32(0.003)) / np.float32(0.012), 0.0, 1.0)
            if far.any():
                blurred = _remap(self.albedo_far, mx, my)
                base += (blurred - base) * far[..., None]
                grain = np.float32(1.0) + (grain - np.float32(1.0)) * (np.float32(1.0) - far)
        out = base * grain[..., None]
        if self.far_mod is not None:
            # Outside the detailed grid the soil repeats mirrored; broad patches hide the repeat.
            edge = np.maximum(np.abs(x), np.abs(y))
            ramp = np.clip((edge - np.float32(0.8 * self.half)) / np.float32(0.2 * self.half), 0.0, 1.0)
            if ramp.any():
                m = cv2.remap(self.far_mod, _wrap(x * np.float32(10.0), 64), _wrap(y * np.float32(10.0), 64),
                              cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
                out *= (np.float32(1.0) + ramp * (m - np.float32(1.0)))[..., None]
        return out.reshape(-1, 3)[:n]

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

    def intersect_grazing(self, origin: np.ndarray, dirs: np.ndarray, t_max: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
        """As `intersect`, for views that look towards the horizon (the harvester's low camera),
        where rays meet the soil at grazing angles metres away: there the safe steps of `intersect`
        crawl and Newton steps wander off on the rough soil. Rays are followed up to `t_max`
        (finite, per pixel: where the greenhouse film or a far limit is); beyond it, or where they
        never come down, t is inf.

        A bracketing march at quarter resolution (steps of the larger of the safe step and 2 %
        of the distance, coarser far away) finds the first sign change of the ray's height above
        the soil and bisects it. Half and then full resolution start from the inverse depth
        upsampled (exact for a plane) and close in by regula falsi inside a 2 % bracket; pixels
        whose bracket does not hold (silhouettes of ridges and clods) are marched again from in
        front of the nearest surface around them.
        """
        f32 = np.float32
        dz = dirs[..., 2]
        h, w = dz.shape
        down = dz < -1e-4
        safe_dz = np.where(down, dz, f32(-1e-4)).astype(f32)
        t_top = np.maximum((f32(self.z_max) - f32(origin[2])) / safe_dz, f32(0.0)).astype(f32)
        t_cap = np.where(down, np.asarray(t_max, f32), f32(0.0)).astype(f32)
        k3 = np.ones((3, 3), np.uint8)
        q = (slice(None, None, 4), slice(None, None, 4))
        tq = self._bracket(origin, dirs[q].reshape(-1, 3), t_top[q].reshape(-1), t_cap[q].reshape(-1), 0.02)
        tq = tq.reshape(dirs[q].shape[:2])
        t2 = self._level(origin, dirs[::2, ::2], tq, t_top[::2, ::2], t_cap[::2, ::2], k3)
        gx, gy = (np.zeros(t2.shape, f32) for _ in range(2))
        on = np.isfinite(t2)
        if on.any():
            d2 = dirs[::2, ::2][on]
            _, gx[on], gy[on] = self.sample(f32(origin[0]) + t2[on] * d2[:, 0], f32(origin[1]) + t2[on] * d2[:, 1])
        n_half = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
        n_half /= np.sqrt(gx * gx + gy * gy + f32(1.0))[..., None]
        t = self._level(origin, dirs, t2, t_top, t_cap, k3)
        return t, n_half

    def _level(self, origin, dirs, t_coarse, t_top, t_cap, k3):
        """One resolution step of `intersect_grazing`: t at the resolution of `dirs` from t at half
        that resolution (inf where no soil)."""
        f32 = np.float32
        h, w = dirs.shape[:2]
        hit_c = np.isfinite(t_coarse).astype(np.uint8)
        filled = np.where(hit_c > 0, t_coarse, np.maximum(t_cap[::2, ::2][: t_coarse.shape[0], : t_coarse.shape[1]],
                                                           f32(1e-3))).astype(f32)
        some = cv2.resize(cv2.dilate(hit_c, k3), (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
        every = cv2.resize(cv2.erode(hit_c, k3), (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
        near = cv2.resize(cv2.erode(filled, k3), (w, h), interpolation=cv2.INTER_NEAREST).reshape(-1)
        start = f32(1.0) / cv2.resize(f32(1.0) / filled, (w, h), interpolation=cv2.INTER_LINEAR)
        start = np.maximum(start, t_top).reshape(-1)
        cap = t_cap.reshape(-1)
        down = dirs[..., 2].reshape(-1) < -1e-4
        d = dirs.reshape(-1, 3)
        out = np.full(h * w, np.inf, f32)
        cand = np.flatnonzero(some.reshape(-1) & down)
        if len(cand) == 0:
            return out.reshape(h, w)
        # Most starts are already on the soil (to a fraction of a millimetre per metre): keep those.
        dc, sc = d[cand], start[cand]
        res = np.abs(f32(origin[2]) + sc * dc[:, 2] - self.sample_height(f32(origin[0]) + sc * dc[:, 0],
                                                                        f32(origin[1]) + sc * dc[:, 1]))
        close = every.reshape(-1)[cand] & (res < f32(6e-4) * (f32(1.0) + sc))
        tc = sc.copy()
        far = np.flatnonzero(~close)
        if len(far):
            tc[far] = self._falsi(origin, dc[far], sc[far], f32(0.02))
        ok = np.isfinite(tc) & every.reshape(-1)[cand] & (tc < cap[cand])
        out[cand[ok]] = tc[ok]
        redo = cand[~ok]
        if len(redo):
            s0 = np.maximum(near[redo] * f32(0.97) - f32(0.01), t_top.reshape(-1)[redo])
            dr = d[redo]
            above = origin[2] + s0 * dr[:, 2] >= self.sample_height(origin[0] + s0 * dr[:, 0],
                                                                    origin[1] + s0 * dr[:, 1])
            s0 = np.where(above, s0, t_top.reshape(-1)[redo]).astype(f32)
            tb = self._bracket(origin, dr, s0, cap[redo], 0.006)
            fine = np.isfinite(tb)
            if fine.any():  # polish where a tight bracket holds (the march's own is good to 1/256)
                tf = self._falsi(origin, dr[fine], tb[fine], f32(0.003))
                tb[fine] = np.where(np.isfinite(tf), tf, tb[fine])
            out[redo] = np.where(np.isfinite(tb) & (tb < cap[redo]), tb, np.inf)
        return out.reshape(h, w)

    def _falsi(self, origin, d, t_start, rel, iterations=4):
        """Root of the ray's height above the soil inside [t (1 - rel), t (1 + rel)] by regula falsi
        (Illinois), for rays (N,3) from estimates t; nan where the bracket does not hold."""
        f32 = np.float32
        ox, oy, oz = (f32(c) for c in origin)
        dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]

        def f(t):
            return oz + t * dz - self.sample_height(ox + t * dx, oy + t * dy)

        lo = t_start * (f32(1.0) - rel) - f32(0.002)
        hi = t_start * (f32(1.0) + rel) + f32(0.002)
        flo, fhi = f(lo), f(hi)
        ok = (flo > 0) & (fhi <= 0)
        side = np.zeros(len(lo), np.int8)
        for _ in range(iterations):
            m = hi - fhi * (hi - lo) / np.where(fhi - flo != 0, fhi - flo, f32(-1e-12))
            m = np.clip(m, lo, hi)
            fm = f(m)
            below = fm <= 0
            # Illinois: halve the value kept at an end that stays twice in a row.
            flo = np.where(below & (side == 1), flo * f32(0.5), flo)
            fhi = np.where(~below & (side == -1), fhi * f32(0.5), fhi)
            hi, fhi = np.where(below, m, hi), np.where(below, fm, fhi)
            lo, flo = np.where(below, lo, m), np.where(below, flo, fm)
            side = np.where(below, np.int8(1), np.int8(-1))
        t = np.where(np.abs(flo) < np.abs(fhi), lo, hi)
        return np.where(ok, t, np.nan).astype(f32)

    def _bracket(self, origin, d, t0, t_max, rel, iterations=600, bisect=8):
        """First t in [t0, t_max] where rays (N,3) go below the soil, then bisection; inf where they
        do not. Steps are the larger of the safe step and rel (1 + t / 8 m) t: finer near the camera,
        coarser far away where a pixel covers centimetres of soil anyway."""
        f32 = np.float32
        ox, oy, oz = (f32(c) for c in origin)
        out = np.full(len(t0), np.inf, f32)
        act = np.flatnonzero(t0 < t_max)
        t = np.asarray(t0, f32)[act].copy()
        tmax = np.asarray(t_max, f32)[act]
        dx, dy, dz = (d[act, k].astype(f32) for k in range(3))
        rate = np.abs(dz) + f32(self.slope_max) * np.sqrt(dx * dx + dy * dy)
        live = np.ones(len(act), bool)
        prev = t.copy()
        rel, grow = f32(rel), f32(rel / 8.0)
        lo_l, hi_l, idx_l = [], [], []
        for _ in range(iterations):
            if len(act) == 0:
                break
            f = oz + t * dz - self.sample_height(ox + t * dx, oy + t * dy)
            below = (f <= 0) & live
            if below.any():
                lo_l.append(prev[below])
                hi_l.append(t[below])
                idx_l.append(act[below])
            live &= ~below & (t < tmax)
            n_live = int(live.sum())
            if n_live < 0.85 * len(live):
                act, t, tmax, dx, dy, dz, rate, f = (a[live] for a in (act, t, tmax, dx, dy, dz, rate, f))
                live = np.ones(len(act), bool)
            prev = t
            t = np.minimum(t + np.maximum(f / rate, (rel + grow * t) * t + f32(0.0005)), tmax)
        if not idx_l:
            return out
        lo, hi, idx = np.concatenate(lo_l), np.concatenate(hi_l), np.concatenate(idx_l)
        dx, dy, dz = (d[idx, k].astype(f32) for k in range(3))
        for _ in range(bisect):
            mid = f32(0.5) * (lo + hi)
            below = oz + mid * dz - self.sample_height(ox + mid * dx, oy + mid * dy) <= 0
            hi = np.where(below, mid, hi)
            lo = np.where(below, lo, mid)
        out[idx] = hi
        return out

    def _march(self, origin, dirs, t, iterations):
        ox, oy, oz = (np.float32(c) for c in origin)
        dx, dy, dz = dirs[..., 0], dirs[..., 1], dirs[..., 2]
        rate = np.abs(dz) + np.float32(self.slope_max) * np.sqrt(dx * dx + dy * dy)
        for _ in range(iterations):
            h = self.sample_height(ox + t * dx, oy + t * dy)
            t = t + np.maximum(oz + t * dz - h, np.float32(0.0)) / rate
        return t

    def _newton(self, origin, dirs, t, iterations, grow: float = 0.0):
        """Newton steps on f(t), each clamped to 2 cm (plus `grow` t) along the ray. Returns t, the
        gradient at the last sample and the last step taken (large where the start was not near a
        root)."""
        ox, oy, oz = (np.float32(c) for c in origin)
        dx, dy, dz = dirs[..., 0], dirs[..., 1], dirs[..., 2]
        for _ in range(iterations):
            h, hx, hy = self.sample(ox + t * dx, oy + t * dy)
            f = oz + t * dz - h
            fp = np.minimum(dz - hx * dx - hy * dy, -0.05 * np.abs(dz) - 1e-4)
            lim = np.float32(0.02) + np.float32(grow) * t if grow else np.float32(0.02)
            step = np.clip(f / fp, -lim, lim)
            t = np.maximum(t - step, 0.0).astype(np.float32)
        return t, (hx, hy), step


def _reflect(u: np.ndarray, n: int) -> np.ndarray:
    """Map coordinates (cells) folded into [-0.5, n - 0.5] as BORDER_REFLECT would read them:
    cv2.remap is an order of magnitude slower on coordinates outside the image."""
    if u.size == 0 or (float(u.min()) >= 0.0 and float(u.max()) <= n - 1):
        return u
    p = np.float32(2 * n)
    v = u + np.float32(0.5)
    v -= np.floor(v * np.float32(1.0 / (2 * n))) * p
    return np.minimum(v, p - v) - np.float32(0.5)


def _wrap(u: np.ndarray, n: int) -> np.ndarray:
    """Map coordinates folded into [0, n) as BORDER_WRAP would read them (see `_reflect`)."""
    return u - np.floor(u * np.float32(1.0 / n)) * np.float32(n)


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


def _tile_noise(rng: np.random.Generator, n: int, coarse: int) -> np.ndarray:
    """As `_smooth_noise`, but tileable (it wraps round seamlessly)."""
    lattice = rng.standard_normal((coarse, coarse)).astype(np.float32)
    big = cv2.resize(np.tile(lattice, (3, 3)), (3 * n, 3 * n), interpolation=cv2.INTER_CUBIC)[n:2 * n, n:2 * n]
    return big / max(float(big.std()), 1e-6)


def _wrap_gradient(h: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """d/dy, d/dx of a tiled grid by central differences across the wrap."""
    gy = (np.roll(h, -1, axis=0) - np.roll(h, 1, axis=0)) / (2 * cell)
    gx = (np.roll(h, -1, axis=1) - np.roll(h, 1, axis=1)) / (2 * cell)
    return gy.astype(np.float32), gx.astype(np.float32)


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
                 cell: float = 0.0025, far: bool = True) -> Terrain:
    """A random ridge. `keep_clear` (K,2) are spear base points no clod or stone may cover.

    The soil is dry and light (45 %) or moist and dark, with more and larger clods (55 %); its
    colour, moisture patches and clod count are drawn per frame."""
    n = int(round(2 * half / cell))
    f32 = np.float32
    moist = rng.random() < 0.55
    wet = float(rng.uniform(0.7, 1.0) if moist else rng.uniform(0.1, 0.45))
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
    n_clods = int(rng.integers(12, 40) * (1.0 + 2.2 * wet if moist else 1.0))
    for _ in range(n_clods):
        cx, cy = rng.uniform(-0.45, 0.45), rng.uniform(-0.3, 0.3)
        rx = rng.uniform(0.008, 0.035 + (0.02 * wet if moist else 0.0))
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
    moisture = np.clip(wet + (0.2 if moist else 0.35) * _smooth_noise(rng, na, 6), 0, 1)
    mul = (1.0 + 0.18 * _smooth_noise(rng, na, 12) + 0.08 * _smooth_noise(rng, na, 90))
    mul *= cv2.resize(ao.astype(f32), small, interpolation=cv2.INTER_AREA)
    # Clods: darker lumps, or in moist soil sometimes lighter, drying crusts.
    clod_gain = rng.uniform(-0.2, 0.12) if moist else 0.25
    mul *= 1.0 - clod_gain * cv2.resize(clod, small, interpolation=cv2.INTER_AREA)
    dry = np.array([0.30, 0.22, 0.13], f32) * f32(rng.uniform(0.8, 1.15)) + rng.uniform(-0.03, 0.03, 3).astype(f32)
    # Moist soil: dark brown to near-black (volcanic soils), a little variation in hue.
    wet_rgb = np.array([0.06, 0.042, 0.03], f32) * f32(rng.uniform(0.6, 1.4)) + \
        rng.uniform(-0.008, 0.008, 3).astype(f32)
    albedo = wet_rgb + (dry - wet_rgb) * (1.0 - moisture)[..., None]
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
    ridge = (float(rng.uniform(0.16, 0.28)), float(rng.uniform(0.12, 0.2)), float(rng.uniform(0.15, 0.2)))
    height += ridge_profile(ys, *ridge).astype(f32)[:, None]
    gy, gx = np.gradient(height, cell)
    grid = cv2.merge([height, gx.astype(f32), gy.astype(f32)])
    albedo = np.ascontiguousarray(albedo, f32)
    far_mod = (1.0 + 0.16 * _tile_noise(rng, 64, 8) + 0.07 * _tile_noise(rng, 64, 16)).astype(f32)
    # Far grid (2 cm cells, 9.6 m = 8 ridge pitches, tiled): the ridge profile plus undulation,
    # roughness and clods, larger where the soil is moist.
    far_grid = far_height = None
    far_slope, far_top = 0.0, 0.0
    if far:
        m = 480
        fh = 0.0028 * _tile_noise(rng, m, 23) + 0.002 * _tile_noise(rng, m, 41) + 0.0012 * _tile_noise(rng, m, 160)
        lumps = np.maximum(_tile_noise(rng, m, 200) * (0.6 + 0.4 * _tile_noise(rng, m, 12)) -
                           (1.0 if moist else 1.4), 0.0)
        fh = fh + (0.008 if moist else 0.005) * lumps ** 1.2
        fy = np.arange(m, dtype=np.float64) * 0.02 - 0.5 * m * 0.02
        yc = fy - 2 * half * np.round(fy / (2 * half))
        fh = (fh + ridge_profile(yc, *ridge)[:, None]).astype(f32)
        fgy, fgx = _wrap_gradient(fh, 0.02)
        far_grid = cv2.merge([fh, fgx, fgy])
        far_height = np.ascontiguousarray(fh)
        far_top = float(fh.max())
        far_slope = float(np.sqrt(fgx ** 2 + fgy ** 2).max()) * 1.05 + \
            float(np.abs(fh).max() + np.abs(height).max()) / (Terrain.FAR_R1 - Terrain.FAR_R0)
    return Terrain(grid=grid, height=np.ascontiguousarray(height), albedo=albedo,
                   grain_offset=(float(rng.uniform(0, 512)), float(rng.uniform(0, 512))), half=half, cell=cell,
                   z_max=max(float(height.max()), far_top) + 0.002,
                   slope_max=float(np.sqrt(gx.astype(f32) ** 2 + gy.astype(f32) ** 2).max()) * 1.05 + 0.05 + far_slope,
                   far=far_grid, far_height=far_height,
                   albedo_far=cv2.GaussianBlur(albedo, (0, 0), 3.0), far_mod=np.clip(far_mod, 0.6, 1.5),
                   soil={"kind": "moist" if moist else "dry", "wetness": round(wet, 3), "clods": n_clods})

"""What lies beyond the soil and the plants: the sky, a horizon band and, in most frames, the
greenhouse the crop grows in (a film tunnel along the ridges: side walls, an arched roof, end walls).

The greenhouse envelope is analytic (planes and a cylinder), so where a ray leaves through the film
its distance is exact; the sky has no distance (depth 0, as a D435i gives). A side film rolled up
for ventilation leaves an opening along the bottom of the walls through which the outdoors (sky
and a far treeline) shows. All radiances are linear RGB on the scale of `shading.Lighting`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache

import cv2
import numpy as np

SKY, WALL, ROOF, END = 0, 1, 2, 3  # what a ray that misses soil and plants meets


@dataclass(frozen=True)
class Environment:
    greenhouse: bool
    yc: float = 0.0  # greenhouse centre line across the ridges (world y)
    half_width: float = 3.0
    eave: float = 1.6  # wall height above the ridge top
    zc: float = -1.0  # roof cylinder axis height
    radius: float = 4.0  # roof cylinder radius
    x_lo: float = -20.0  # end walls
    x_hi: float = 20.0
    opening: float = 0.0  # side film rolled up to this height (0: closed)
    film_tint: tuple = (1.0, 1.0, 1.0)
    film_haze: float = 0.5  # 0 clear new film .. 1 milky old film
    film_transmit: float = 0.75
    cloud_cover: float = 0.3
    cloud_offset: tuple = (0.0, 0.0)
    band_phase: tuple = (0.0, 0.0, 0.0)  # treeline shape
    band_height: float = 0.04  # treeline elevation, radians
    band_color: tuple = (0.05, 0.07, 0.035)
    haze: float = 0.4

    @property
    def ground_z(self) -> float:
        return -0.18

    def summary(self) -> dict:
        d = {"greenhouse": self.greenhouse, "cloud_cover": round(self.cloud_cover, 3)}
        if self.greenhouse:
            d.update({"width_m": round(2 * self.half_width, 3), "centre_y_m": round(self.yc, 3),
                      "eave_m": round(self.eave, 3), "ridge_m": round(self.zc + self.radius, 3),
                      "ends_x_m": [round(self.x_lo, 3), round(self.x_hi, 3)],
                      "side_opening_m": round(self.opening, 3), "film_haze": round(self.film_haze, 3)})
        return d

    # -- geometry ------------------------------------------------------------------------------
    def exit(self, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Where rays origin + t dirs (any scale, (...,3) float32) leave the greenhouse: t (inf
        where they go out through an opening, or in the open field) and the surface (SKY, WALL,
        ROOF, END) per ray."""
        shape = dirs.shape[:-1]
        if not self.greenhouse:
            return np.full(shape, np.inf, np.float32), np.zeros(shape, np.uint8)
        f32 = np.float32
        ox, oy, oz = (f32(c) for c in origin)
        dx, dy, dz = dirs[..., 0], dirs[..., 1], dirs[..., 2]
        inf = f32(np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            wall_y = np.where(dy > 0, f32(self.yc + self.half_width), f32(self.yc - self.half_width))
            t_wall = np.where(np.abs(dy) > 1e-7, (wall_y - oy) / dy, inf)
            end_x = np.where(dx > 0, f32(self.x_hi), f32(self.x_lo))
            t_end = np.where(np.abs(dx) > 1e-7, (end_x - ox) / dx, inf)
            # Roof: the far root of the cylinder (y - yc)^2 + (z - zc)^2 = R^2; the camera is inside.
            py, pz = oy - f32(self.yc), oz - f32(self.zc)
            a = dy * dy + dz * dz
            b = py * dy + pz * dz
            c = py * py + pz * pz - f32(self.radius ** 2)
            t_roof = (-b + np.sqrt(np.maximum(b * b - a * c, 0))) / a
            t_roof = np.where((a > 1e-9) & (dz > 0) & (oz + t_roof * dz >= f32(self.eave)), t_roof, inf)
        t_wall = np.where(t_wall > 0, t_wall, inf)
        t_end = np.where(t_end > 0, t_end, inf)
        t = np.minimum(np.minimum(t_wall, t_end), t_roof)
        surf = np.full(shape, ROOF, np.uint8)
        surf[t == t_end] = END
        surf[t == t_wall] = WALL
        # The rolled-up side film: rays that meet the wall below the opening height go outdoors.
        if self.opening > 0:
            z_hit = oz + t_wall * dz
            out = (surf == WALL) & (z_hit < f32(self.opening))
            t = np.where(out, inf, t)
            surf[out] = SKY
        surf[~np.isfinite(t)] = SKY
        return t.astype(np.float32), surf

    def filter_light(self, light):
        """Sun and sky under the film: the direct sun is dimmed and partly scattered into sky light."""
        if not self.greenhouse:
            return light
        direct = self.film_transmit * (1.0 - 0.55 * self.film_haze)
        scattered = 0.35 * self.film_haze * self.film_transmit
        return replace(light, sun_rgb=light.sun_rgb * direct,
                       sky_rgb=light.sky_rgb * self.film_transmit + light.sun_rgb * scattered * 0.25)

    # -- radiance ------------------------------------------------------------------------------
    def sky(self, d: np.ndarray, light, clouds: bool = True, sun_disc: bool = True) -> np.ndarray:
        """Radiance of the open sky (and the treeline below `band_height`) along unit directions."""
        f32 = np.float32
        el = d[:, 2]
        sky_rgb = light.sky_rgb.astype(f32)
        if light.weather == "cloudy":
            zen, hor = np.array([0.95, 0.97, 1.0], f32) * 1.9, np.array([1.0, 1.0, 1.0], f32) * 2.3
        elif light.weather == "low-light":
            zen, hor = np.array([0.35, 0.45, 0.8], f32) * 1.6, np.array([1.35, 0.95, 0.65], f32) * 2.6
        else:
            zen, hor = np.array([0.45, 0.62, 1.0], f32) * 1.5, np.array([0.95, 0.98, 1.0], f32) * 2.6
        w = np.clip(el, 0, 1) ** f32(0.45)
        rad = (hor[None] * (1 - w)[:, None] + zen[None] * w[:, None]) * sky_rgb[None]
        sun = light.sun_dir_w.astype(f32)
        cosang = np.clip(d @ sun, -1, 1)
        ang = np.arccos(cosang).astype(f32)
        cover = np.zeros(len(d), f32)
        if clouds:
            up = np.flatnonzero(el > 0.004)
            if len(up):
                k = f32(0.5) / (el[up] + f32(0.06))
                u = d[up, 0] * k * f32(60.0) + f32(self.cloud_offset[0])
                v = d[up, 1] * k * f32(60.0) + f32(self.cloud_offset[1])
                n = cv2.remap(_cloud_tile(), _map(_wrap(u)), _map(_wrap(v)), cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_WRAP).reshape(-1)[: len(up)]
                thr = f32(1.0 - 2.0 * self.cloud_cover)
                cover[up] = np.clip((n - thr) / f32(0.7), 0, 1) * np.clip(el[up] * 25, 0, 1)
            lit = f32(1.0) if light.weather != "cloudy" else f32(0.7)
            cloud = (sky_rgb * f32(2.2) * lit + light.sun_rgb.astype(f32) * f32(0.25))[None] * \
                (f32(0.8) + f32(0.2) * np.clip(el, 0, 1))[:, None]
            rad = rad * (1 - cover)[:, None] + cloud * cover[:, None]
        # The sun: a disc far brighter than anything else, a tight halo and a broad glow.
        s_rgb = light.sun_rgb.astype(f32)
        glow = f32(0.9) * np.exp(-ang / f32(0.035)) + f32(0.35) * np.exp(-ang / f32(0.25))
        glow *= f32(1.0) - f32(0.6) * cover
        rad += glow[:, None] * s_rgb[None]
        if sun_disc:
            rad[ang < f32(0.0047)] += s_rgb * f32(40.0) * (f32(1) - f32(0.9) * cover[ang < f32(0.0047)])[:, None]
        # Treeline / neighbouring houses on the horizon, hazy with distance.
        az = np.arctan2(d[:, 1], d[:, 0])
        p = self.band_phase
        band = f32(self.band_height) * (f32(1.0) + f32(0.45) * np.sin(az * 3 + f32(p[0])) +
                                         f32(0.3) * np.sin(az * 7 + f32(p[1])) + f32(0.2) * np.sin(az * 17 + f32(p[2])))
        below = np.flatnonzero(el < band)
        if len(below):
            irr = sky_rgb * f32(0.8) + s_rgb * f32(max(light.sun_dir_w[2], 0.0) * 0.8)
            veg = np.array(self.band_color, f32) * irr
            depth = np.clip((band[below] - el[below]) / f32(max(self.band_height, 1e-3)), 0, 1)
            haze = f32(self.haze) * (f32(1.0) - f32(0.5) * depth)
            rad[below] = veg[None] * (1 - haze)[:, None] + rad[below] * haze[:, None]
        return rad

    def film(self, d: np.ndarray, points: np.ndarray, surf: np.ndarray, light) -> np.ndarray:
        """Radiance of the greenhouse film seen from inside: the sky through it, softened by its haze,
        light scattered in it (a broad halo round the sun), folds and dirt."""
        f32 = np.float32
        haze = f32(self.film_haze)
        through = self.sky(d, light, clouds=True, sun_disc=False) * (f32(1) - haze)
        sky_rgb = light.sky_rgb.astype(f32)
        s_rgb = light.sun_rgb.astype(f32)
        ang = np.arccos(np.clip(d @ light.sun_dir_w.astype(f32), -1, 1)).astype(f32)
        scatter = (sky_rgb * f32(1.9) + s_rgb * f32(0.25))[None] + \
            (f32(1.4) * np.exp(-ang / f32(0.3)))[:, None] * s_rgb[None]
        rad = f32(self.film_transmit) * (through + haze * scatter)
        # Folds and dirt, in the film's own coordinates.
        along = np.where(surf == END, points[:, 1], points[:, 0]).astype(f32)
        up = points[:, 2].astype(f32)
        n = cv2.remap(_cloud_tile(), _map(_wrap(along * f32(40.0))), _map(_wrap(up * f32(25.0) + f32(100.0))),
                      cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_WRAP).reshape(-1)[: len(d)]
        folds = f32(1.0) + f32(0.12) * np.sin(along * f32(9.0) + n * f32(3.0)) + f32(0.08) * n
        skirt = f32(0.55) + f32(0.45) * np.clip((up - f32(0.05)) / f32(0.45), 0, 1)  # dirty bottom of the walls
        rad *= (folds * skirt)[:, None] * np.array(self.film_tint, f32)[None]
        return rad

    def radiance(self, dirs: np.ndarray, t: np.ndarray, surf: np.ndarray, origin: np.ndarray, light) -> np.ndarray:
        """Radiance of rays (N,3, any scale) that meet only the environment."""
        f32 = np.float32
        d = dirs / np.sqrt(np.einsum("ij,ij->i", dirs, dirs))[:, None]
        d = d.astype(f32)
        out = np.empty((len(d), 3), f32)
        sky = surf == SKY
        if sky.any():
            out[sky] = self.sky(d[sky], light)
        if (~sky).any():
            pts = origin.astype(f32)[None] + dirs[~sky] * t[~sky][:, None]
            out[~sky] = self.film(d[~sky], pts, surf[~sky], light)
        return out


def make_environment(rng: np.random.Generator, weather: str, camera_y: float, greenhouse_prob: float
                     ) -> Environment:
    """A random sky, treeline and (with `greenhouse_prob`) greenhouse around the camera."""
    cover = {"sunny": rng.uniform(0.0, 0.45), "cloudy": rng.uniform(0.75, 1.0),
             "low-light": rng.uniform(0.1, 0.7)}[weather]
    common = dict(cloud_cover=float(cover), cloud_offset=(float(rng.uniform(0, 512)), float(rng.uniform(0, 512))),
                  band_phase=tuple(float(x) for x in rng.uniform(0, 2 * np.pi, 3)),
                  band_height=float(np.deg2rad(rng.uniform(1.0, 5.0))),
                  band_color=tuple(float(x) for x in np.array([0.05, 0.075, 0.035]) * rng.uniform(0.7, 1.4)),
                  haze=float(rng.uniform(0.2, 0.6)))
    if rng.random() >= greenhouse_prob:
        return Environment(greenhouse=False, **common)
    half = rng.uniform(2.6, 3.8)
    # The camera and the spears are inside, at least 0.9 m from a wall.
    yc = camera_y + rng.uniform(-1, 1) * (half - 1.2)
    eave = rng.uniform(1.3, 2.0)
    top = eave + rng.uniform(0.8, 1.6)
    # Circle through (yc +- half, eave) with its top at `top`.
    zc = (top * top - eave * eave - half * half) / (2 * (top - eave))
    radius = top - zc
    opening = rng.uniform(0.5, 1.3) if rng.random() < 0.45 else 0.0
    tint = np.array([1.0, 1.0, 1.0]) + rng.uniform(-0.05, 0.05, 3)
    tint[1] += rng.uniform(0.0, 0.05)  # polyolefin film is often a little green-blue
    return Environment(greenhouse=True, yc=float(yc), half_width=float(half), eave=float(eave), zc=float(zc),
                       radius=float(radius), x_lo=float(-rng.uniform(6, 40)), x_hi=float(rng.uniform(6, 40)),
                       opening=float(opening), film_tint=tuple(float(x) for x in tint),
                       film_haze=float(rng.uniform(0.25, 0.95)), film_transmit=float(rng.uniform(0.6, 0.88)),
                       **common)


def _wrap(u: np.ndarray, n: int = 512) -> np.ndarray:
    return (u - np.floor(u * np.float32(1.0 / n)) * np.float32(n)).astype(np.float32)


def _map(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, np.float32).reshape(-1)
    pad = (-len(a)) % 1024
    return np.concatenate([a, np.zeros(pad, np.float32)]).reshape(-1, 1024)


@lru_cache(maxsize=1)
def _cloud_tile() -> np.ndarray:
    """Tileable fractal noise (zero mean, unit-ish spread) for clouds and film folds."""
    rng = np.random.default_rng(0xC10D)
    size = 512
    out = np.zeros((size, size), np.float32)
    for cells, amp in ((4, 1.0), (8, 0.5), (16, 0.3), (32, 0.18), (64, 0.1)):
        lattice = rng.standard_normal((cells, cells)).astype(np.float32)
        tiled = np.tile(lattice, (3, 3))
        up = cv2.resize(tiled, (3 * size, 3 * size), interpolation=cv2.INTER_CUBIC)[size:2 * size, size:2 * size]
        out += amp * up
    return out / float(out.std())

"""Random asparagus-bed scenes: spear clusters and distractors as capsule chains, with exact truth.

Everything here is in the world frame (X along the ridge, Y across, Z up, ridge top z = 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ys3am_edge.sim.raycast import Capsules, chain
from ys3am_edge.sim.terrain import Terrain, make_terrain

UP = np.array([0.0, 0.0, 1.0])

# Object kinds; the material decides the colour model in shading.py.
SPEAR, WEED, ROD, FERN, HOSE = "spear", "weed", "steel_rod", "mother_stem", "drip_hose"


@dataclass
class SceneObject:
    kind: str
    color: np.ndarray  # linear RGB base albedo
    spear: int = -1  # index into Scene.spears, -1 for distractors
    gloss: float = 0.0  # specular strength
    params: dict = field(default_factory=dict)


@dataclass
class SpearTruth:
    """One spear, world frame. `axis` runs from the base (on the soil) to the apex."""

    cluster: int
    axis: np.ndarray  # (M+1,3)
    radius: np.ndarray  # (M+1,) radius at each axis vertex; segment i is rendered at their mean
    length: float
    cut_point: np.ndarray  # (3,)
    head_start: float  # arc length where the bud (bract-covered head) begins

    @property
    def base(self) -> np.ndarray:
        return self.axis[0]

    @property
    def tip(self) -> np.ndarray:
        return self.axis[-1]


@dataclass
class Scene:
    terrain: Terrain
    capsules: Capsules
    objects: list[SceneObject]
    spears: list[SpearTruth]
    cluster_centres: np.ndarray  # (C,3)
    cut_height: float


def _cross(a, b) -> np.ndarray:
    """Cross product of two 3-vectors (np.cross costs ~10 us of overhead per call)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.sqrt(v @ v)


def _perpendicular(v: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return _unit(_cross(v, rng.standard_normal(3)))


def bent_polyline(start: np.ndarray, direction: np.ndarray, length: float, bend_axis: np.ndarray,
                  total_bend: float, stations: np.ndarray) -> np.ndarray:
    """Points at arc lengths `stations` (0..length) of a curve whose direction turns steadily about
    `bend_axis` (unit), by `total_bend` radians over `length` (Rodrigues, all stations at once)."""
    stations = np.asarray(stations, float)
    mid = 0.5 * (stations[:-1] + stations[1:])
    ang = (total_bend * mid / length)[:, None]
    v = np.asarray(direction, float)
    k = np.asarray(bend_axis, float)
    dirs = v * np.cos(ang) + _cross(k, v) * np.sin(ang) + k * (k @ v) * (1 - np.cos(ang))
    steps = dirs * np.diff(stations)[:, None]
    return np.vstack([start, np.asarray(start, float) + np.cumsum(steps, axis=0)])


def _arc_point(axis: np.ndarray, height: float, base: np.ndarray) -> np.ndarray:
    """The point on the polyline whose height above the base (along world up) is `height`."""
    h = (axis - base) @ UP
    if height <= 0.0:
        d0 = _unit(axis[1] - axis[0])
        return base + d0 * (height / max(d0 @ UP, 1e-3))
    k = int(np.searchsorted(h, height))
    if k >= len(axis):
        return axis[-1].copy()
    k = max(k, 1)
    f = (height - h[k - 1]) / max(h[k] - h[k - 1], 1e-9)
    return axis[k - 1] + f * (axis[k] - axis[k - 1])


def _spear_color(rng: np.random.Generator) -> np.ndarray:
    # Green asparagus: yellow-green to blue-green, linear RGB.
    g = rng.uniform(0.22, 0.34)
    return np.array([g * rng.uniform(0.45, 0.7), g, g * rng.uniform(0.18, 0.35)])


def make_spear(rng: np.random.Generator, base_xy: np.ndarray, terrain: Terrain, outward: np.ndarray,
               cluster: int, cut_height: float) -> tuple[SpearTruth, np.ndarray, np.ndarray]:
    """A spear from its base on the soil. Returns its truth and its render chain (points, radii)."""
    if rng.random() < 0.3:
        length = rng.uniform(0.05, 0.15)  # immature
    else:
        length = rng.uniform(0.15, 0.40)
    r0 = rng.uniform(0.004, 0.010) * (0.85 + 0.3 * min(length / 0.3, 1.0))
    r0 = float(np.clip(r0, 0.004, 0.010))
    tilt = np.deg2rad(rng.uniform(0.0, 20.0))
    az_out = np.arctan2(outward[1], outward[0]) if np.linalg.norm(outward) > 1e-6 else rng.uniform(0, 2 * np.pi)
    az = az_out + rng.uniform(-1.0, 1.0)
    d0 = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
    bend_axis = _perpendicular(d0, rng)
    bend = np.deg2rad(rng.uniform(0.0, 12.0))
    head = min(max(0.025, 0.12 * length), 0.45 * length)
    n_body = int(np.clip(np.ceil((length - head) / 0.022), 3, 16))
    stations = np.concatenate([np.linspace(0.0, length - head, n_body + 1),
                               (length - head) + head * np.array([0.25, 0.5, 0.7, 0.85, 0.95, 1.0])])
    h, _, _ = terrain.sample(np.array([base_xy[0]]), np.array([base_xy[1]]))
    base = np.array([base_xy[0], base_xy[1], float(h[0])])
    axis = bent_polyline(base, d0, length, bend_axis, bend, stations)
    u = stations / length
    uh = (length - head) / length
    body = r0 * (1.0 - 0.28 * u)
    q = np.clip((u - uh) / (1.0 - uh), 0.0, 1.0)
    # The bud: a little fuller than the stem below it, closing to a blunt point.
    head_r = r0 * (1.0 - 0.28 * uh) * (1.0 + 0.08 * np.sin(np.pi * np.minimum(q * 1.6, 1.0))) * \
        np.clip(1.0 - q ** 2.0, 0, 1) ** 0.7
    radius = np.where(u <= uh, body, head_r)
    radius[-1] = max(0.3 * r0, 0.0015)
    radius = np.maximum(radius, 0.0015)
    cut = _arc_point(axis, cut_height, base)
    truth = SpearTruth(cluster=cluster, axis=axis, radius=radius, length=float(length),
                       cut_point=cut, head_start=float(length - head))
    # Render chain: a buried stub below the base, the body, and a last capsule shortened so its
    # end sphere touches the apex exactly.
    seg_r = 0.5 * (radius[:-1] + radius[1:])
    pts = axis.copy()
    last_dir = _unit(pts[-1] - pts[-2])
    pts[-1] = pts[-1] - last_dir * seg_r[-1]
    stub = base - d0 * 0.025
    pts = np.vstack([stub, pts])
    seg_r = np.concatenate([[radius[0]], seg_r])
    return truth, pts, seg_r


def generate_scene(rng: np.random.Generator, cut_height: float) -> Scene:
    n_clusters = int(rng.choice([1, 1, 2, 2, 3]))
    centres = []
    while len(centres) < n_clusters:
        c = np.array([rng.uniform(-0.13, 0.13), rng.uniform(-0.08, 0.08)])
        if all(np.linalg.norm(c - o) > 0.09 for o in centres):
            centres.append(c)
    bases, clusters = [], []
    for ci, c in enumerate(centres):
        n = int(rng.integers(1, 7))
        for _ in range(60):
            if sum(1 for k in clusters if k == ci) >= n:
                break
            p = c + rng.uniform(-1, 1, 2) * rng.uniform(0.0, 0.045)
            if all(np.linalg.norm(p - b) > 0.022 for b in bases):
                bases.append(p)
                clusters.append(ci)
    bases = np.array(bases)
    terrain = make_terrain(rng, keep_clear=bases)
    objects: list[SceneObject] = []
    parts: list[Capsules] = []
    spears: list[SpearTruth] = []
    for p, ci in zip(bases, clusters):
        truth, pts, seg_r = make_spear(rng, p, terrain, p - centres[ci], ci, cut_height)
        obj = len(objects)
        objects.append(SceneObject(SPEAR, _spear_color(rng), spear=len(spears), gloss=rng.uniform(0.15, 0.35),
                                   params={"head_start": truth.head_start, "length": truth.length,
                                           "bract_phase": float(rng.uniform(0, 2 * np.pi)),
                                           "purple": float(rng.uniform(0.0, 1.0))}))
        parts.append(chain(pts, seg_r, obj, s_start=-0.025))
        spears.append(truth)
    centres3 = np.array([[c[0], c[1], 0.0] for c in centres])
    _add_distractors(rng, terrain, centres3, bases, objects, parts)
    return Scene(terrain=terrain, capsules=Capsules.concat(parts), objects=objects, spears=spears,
                 cluster_centres=centres3, cut_height=cut_height)


def _on_soil(terrain: Terrain, xy: np.ndarray, lift: float = 0.0) -> np.ndarray:
    xy = np.atleast_2d(xy)
    h, _, _ = terrain.sample(xy[:, 0], xy[:, 1])
    return np.column_stack([xy, h + lift])


def _add_distractors(rng, terrain, centres, bases, objects, parts) -> None:
    def add(kind, color, pts, radii, gloss=0.0, **params):
        obj = len(objects)
        objects.append(SceneObject(kind, np.asarray(color, float), gloss=gloss, params=params))
        parts.append(chain(pts, radii, obj))

    near = centres[rng.integers(len(centres))][:2]
    # Grass tufts, often right at a cluster so they hide spear bases.
    for _ in range(int(rng.integers(0, 6))):
        anchor = near if rng.random() < 0.5 else centres[rng.integers(len(centres))][:2]
        c = anchor + rng.uniform(-1, 1, 2) * rng.uniform(0.03, 0.16)
        col = np.array([rng.uniform(0.08, 0.16), rng.uniform(0.18, 0.3), rng.uniform(0.03, 0.07)])
        for _ in range(int(rng.integers(3, 11))):
            p0 = _on_soil(terrain, c + rng.normal(0, 0.008, 2), -0.005)[0]
            ln = rng.uniform(0.04, 0.18)
            az = rng.uniform(0, 2 * np.pi)
            tilt = np.deg2rad(rng.uniform(5, 35))
            d = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
            bend_axis = _unit(_cross(d, UP)) if tilt > 0.01 else _perpendicular(d, rng)
            st = np.linspace(0, ln, 6)
            pts = bent_polyline(p0, d, ln, -bend_axis, np.deg2rad(rng.uniform(30, 100)), st)
            r = rng.uniform(0.0008, 0.0018) * np.linspace(1.0, 0.45, 5)
            add(WEED, col * rng.uniform(0.8, 1.2), pts, r, gloss=0.1)
    # Broad-leaved rosettes: short, thick, nearly flat leaves.
    for _ in range(int(rng.integers(0, 3))):
        c = centres[rng.integers(len(centres))][:2] + rng.uniform(-1, 1, 2) * rng.uniform(0.05, 0.2)
        col = np.array([rng.uniform(0.06, 0.12), rng.uniform(0.15, 0.25), rng.uniform(0.04, 0.08)])
        for k in range(int(rng.integers(4, 8))):
            az = 2 * np.pi * k / 6 + rng.normal(0, 0.3)
            p0 = _on_soil(terrain, c, 0.0)[0]
            d = _unit(np.array([np.cos(az), np.sin(az), rng.uniform(0.15, 0.5)]))
            ln = rng.uniform(0.02, 0.05)
            pts = np.array([p0, p0 + d * ln * 0.5, p0 + d * ln])
            r0 = rng.uniform(0.003, 0.006)
            add(WEED, col, pts, [r0, r0 * 0.7], gloss=0.2)
    # Steel support rods.
    if rng.random() < 0.5:
        for _ in range(int(rng.integers(1, 3))):
            c = centres[rng.integers(len(centres))][:2]
            ang = rng.uniform(0, 2 * np.pi)
            p = c + rng.uniform(0.06, 0.25) * np.array([np.cos(ang), np.sin(ang)])
            if len(bases) and np.min(np.linalg.norm(bases - p, axis=1)) < 0.02:
                continue
            p0 = _on_soil(terrain, p, -0.05)[0]
            tilt = np.deg2rad(rng.uniform(0, 3))
            d = np.array([np.sin(tilt), 0.0, np.cos(tilt)])
            h = rng.uniform(0.45, 1.0)
            pts = np.array([p0, p0 + d * h / 2, p0 + d * h])
            r = rng.uniform(0.004, 0.006)
            rust = rng.uniform(0, 1)
            col = np.array([0.3, 0.3, 0.31]) * (1 - rust) + np.array([0.28, 0.13, 0.06]) * rust
            add(ROD, col, pts, [r, r], gloss=0.9 * (1 - rust) + 0.15)
    # Fern-like mother stems: tall stalks with thin branches and branchlets.
    if rng.random() < 0.5:
        for _ in range(int(rng.integers(1, 3))):
            c = centres[rng.integers(len(centres))][:2]
            ang = rng.uniform(0, 2 * np.pi)
            p = c + rng.uniform(0.05, 0.2) * np.array([np.cos(ang), np.sin(ang)])
            p0 = _on_soil(terrain, p, -0.01)[0]
            tilt, az = np.deg2rad(rng.uniform(0, 15)), rng.uniform(0, 2 * np.pi)
            d = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
            h = rng.uniform(0.5, 1.0)
            st = np.linspace(0, h, 5)
            stem = bent_polyline(p0, d, h, _perpendicular(d, rng), np.deg2rad(rng.uniform(0, 10)), st)
            rs = rng.uniform(0.003, 0.005)
            col = np.array([rng.uniform(0.05, 0.1), rng.uniform(0.13, 0.2), rng.uniform(0.04, 0.07)])
            add(FERN, col, stem, np.full(4, rs), gloss=0.15)
            s = rng.uniform(0.15, 0.3)
            while s < h - 0.05:
                k = min(int(s / h * 4), 3)
                f = s / h * 4 - k
                q = stem[k] + f * (stem[k + 1] - stem[k])
                baz = rng.uniform(0, 2 * np.pi)
                bd = _unit(np.array([np.cos(baz), np.sin(baz), rng.uniform(0.3, 1.2)]))
                bl = rng.uniform(0.05, 0.15)
                bpts = bent_polyline(q, bd, bl, _unit(_cross(bd, UP)), np.deg2rad(30), np.linspace(0, bl, 3))
                add(FERN, col * 1.1, bpts, [0.0011, 0.0008])
                for j in range(int(rng.integers(2, 5))):
                    qq = bpts[1] + (bpts[2] - bpts[1]) * (j / 4)
                    sd = _unit(bd + rng.normal(0, 0.6, 3))
                    add(FERN, col * 1.25, np.array([qq, qq + sd * rng.uniform(0.015, 0.04)]), [0.0005])
                s += rng.uniform(0.03, 0.07)
    # Drip irrigation hose lying along the ridge.
    if rng.random() < 0.5:
        y0 = rng.uniform(-0.15, 0.15)
        if not np.any(np.abs(centres[:, 1] - y0) < 0.03):
            xs = np.linspace(-1.2, 1.2, 25)
            ys = y0 + 0.01 * np.sin(xs * rng.uniform(2, 6) + rng.uniform(0, 6))
            r = 0.008
            pts = _on_soil(terrain, np.column_stack([xs, ys]), r)
            add(HOSE, [0.025, 0.025, 0.027], pts, np.full(len(xs) - 1, r), gloss=0.5)

"""Mother stalks: the fern of last year's (or this summer's kept) asparagus plants.

Tall (0.5-1.9 m, often out of the picture), thin, branching and feathery, green to brownish-green
or straw-yellow; near the soil the main stem is as thick as a spear and looks like one (ribbed,
with bract scales), which makes it the harvester's main false alarm. Each plant is returned as a
list of parts (capsule groups) that the scene adds all together or not at all.

Level of detail by distance to the camera: 2 = stem, branches, branchlets and needle-like
cladophylls; 1 = without the cladophylls; 0 = stem and branches only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

UP = np.array([0.0, 0.0, 1.0])


@dataclass
class Part:
    """Disjoint capsules (a[i], b[i], r[i]) of one colour; `stem` parts are chains with arc length."""

    kind: str
    color: np.ndarray
    a: np.ndarray
    b: np.ndarray
    r: np.ndarray
    gloss: float = 0.0
    params: dict = field(default_factory=dict)
    s0: np.ndarray | None = None
    stem: bool = False


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (...,3) arrays (np.cross has a large fixed cost)."""
    a, b = np.broadcast_arrays(a, b)
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1], a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def _rotate(v: np.ndarray, k: np.ndarray, ang: np.ndarray) -> np.ndarray:
    """Rodrigues: rows of v turned about unit rows of k by ang (radians, per row)."""
    c, s = np.cos(ang)[..., None], np.sin(ang)[..., None]
    return v * c + _cross(k, v) * s + k * np.sum(k * v, axis=-1, keepdims=True) * (1 - c)


def _polyline(start, d, length, bend_axis, bend, n):
    """n+1 points of a curve from `start` turning steadily about `bend_axis` by `bend` radians."""
    st = np.linspace(0.0, length, n + 1)
    mid = 0.5 * (st[:-1] + st[1:])
    dirs = _rotate(np.broadcast_to(d, (n, 3)), np.broadcast_to(bend_axis, (n, 3)), bend * mid / length)
    return np.vstack([start, start + np.cumsum(dirs * np.diff(st)[:, None], axis=0)])


def stalk_colours(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(base, top, foliage) linear RGB and the plant's age (0 fresh green .. 1 dry straw)."""
    age = float(rng.beta(1.2, 1.6))
    g = rng.uniform(0.17, 0.3)
    base = np.array([g * rng.uniform(0.45, 0.75), g, g * rng.uniform(0.15, 0.35)])
    fresh = np.array([0.07, 0.15, 0.045]) * rng.uniform(0.8, 1.3)
    dry = np.array([rng.uniform(0.26, 0.4), rng.uniform(0.2, 0.3), rng.uniform(0.07, 0.12)])
    brown = np.array([0.16, 0.11, 0.05]) * rng.uniform(0.8, 1.3)
    old = dry if rng.random() < 0.55 else brown
    top = fresh * (1 - age) + old * age
    # The foot of the stem is spear-like green, but duller and yellower than a spear, more so the older.
    base = base * (0.75 - 0.25 * age) + top * (0.25 + 0.25 * age)
    foliage = (np.array([0.06, 0.14, 0.04]) * rng.uniform(0.8, 1.4)) * (1 - age) + old * 1.1 * age
    return base, top, foliage, age


def mother_stalk(rng: np.random.Generator, base: np.ndarray, lod: int, tall: tuple[float, float] = (0.5, 1.9)
                 ) -> tuple[list[Part], dict]:
    """One plant standing at `base` (on the soil). Returns its parts and a summary for the truth."""
    height = rng.uniform(*tall)
    r0 = rng.uniform(0.005, 0.012)
    tilt, az = np.deg2rad(rng.uniform(0, 14)), rng.uniform(0, 2 * np.pi)
    d0 = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
    bend_axis = _unit(_cross(d0, _unit(np.array([np.cos(az + 1.3), np.sin(az + 1.3), 0.2]))))
    n_seg = 16
    stem = _polyline(base - d0 * 0.02, d0, height + 0.02, bend_axis, np.deg2rad(rng.uniform(0, 20)), n_seg)
    u = np.linspace(0.0, 1.0, n_seg + 1)
    rad = np.maximum(r0 * (1.0 - 0.72 * u ** 0.8), 0.0012)
    seg_r = 0.5 * (rad[:-1] + rad[1:])
    seg_len = np.linalg.norm(np.diff(stem, axis=0), axis=1)
    s0 = np.concatenate([[-0.02], -0.02 + np.cumsum(seg_len)[:-1]])
    base_rgb, top_rgb, foliage, age = stalk_colours(rng)
    parts = [Part("mother_stem", base_rgb, stem[:-1], stem[1:], seg_r, gloss=rng.uniform(0.08, 0.3), stem=True,
                  s0=s0, params={"stem": 1.0, "top_r": float(top_rgb[0]), "top_g": float(top_rgb[1]),
                                 "top_b": float(top_rgb[2]), "fade": float(rng.uniform(0.12, 0.45)),
                                 "bract_phase": float(rng.uniform(0, 2 * np.pi)),
                                 "bract_pitch": float(rng.uniform(0.035, 0.07)),
                                 "purple": float(rng.uniform(0.0, 0.5))})]
    # Branches from some way up the stem, longest low down (a narrow cone), pointing up and out,
    # about the golden angle apart.
    h0 = height * rng.uniform(0.22, 0.55)
    lmax = rng.uniform(0.1, 0.35) * min(height / 1.2, 1.3)
    spacing = rng.uniform(0.035, 0.08)
    gaps = spacing * rng.uniform(0.7, 1.3, int((height - h0) / (0.7 * spacing)) + 2)
    sb = h0 + np.concatenate([[0.0], np.cumsum(gaps)])
    sb = sb[sb < height - 0.03]
    nb = len(sb)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)]) - 0.02
    q = np.stack([np.interp(sb, cum, stem[:, k]) for k in range(3)], axis=1)
    rel = (sb - h0) / max(height - h0, 1e-3)
    bl = lmax * (0.35 + 0.65 * np.sin(np.pi * (0.2 + 0.75 * (1 - rel)))) * rng.uniform(0.7, 1.2, nb)
    baz = rng.uniform(0, 2 * np.pi) + np.arange(nb) * 2.4 + rng.normal(0, 0.3, nb)
    el = np.deg2rad(rng.uniform(20, 60, nb))
    bd = np.stack([np.cos(el) * np.cos(baz), np.cos(el) * np.sin(baz), np.sin(el)], axis=1)
    axis = _unit(_cross(bd, UP[None]))
    droop = np.deg2rad(rng.uniform(-10, 45, nb))
    p1 = q + _rotate(bd, axis, 0.25 * droop) * (0.5 * bl)[:, None]
    p2 = p1 + _rotate(bd, axis, 0.75 * droop) * (0.5 * bl)[:, None]
    r_b = rng.uniform(0.0011, 0.002, nb)
    if nb:
        parts.append(Part("mother_fern", top_rgb * rng.uniform(0.95, 1.15), np.vstack([q, p1]), np.vstack([p1, p2]),
                          np.concatenate([r_b, 0.7 * r_b]), gloss=0.1))
    if lod >= 1 and nb:
        # Branchlets along each branch, feathery cladophylls on them.
        n_tw = np.maximum((bl / rng.uniform(0.015, 0.03)).astype(int), 1)
        host = np.repeat(np.arange(nb), n_tw)
        w = rng.uniform(0.15, 1.0, len(host))
        on = q[host] + (p2[host] - q[host]) * w[:, None]
        tdir = _unit(bd[host] + rng.normal(0, 0.75, (len(host), 3)) + np.array([0, 0, 0.3]))
        tend = on + tdir * (rng.uniform(0.02, 0.06, len(host)) * (1.1 - 0.5 * w))[:, None]
        parts.append(Part("mother_fern", foliage * rng.uniform(0.9, 1.1), on, tend,
                          rng.uniform(0.0006, 0.0009, len(host)), gloss=0.05))
        if lod >= 2:
            sparse = 0.35 if age > 0.7 else 1.0  # dry plants have lost most of their needles
            m = int(len(host) * rng.uniform(2, 4.5) * sparse) + 1
            tw = rng.integers(0, len(host), m)
            p = on[tw] + (tend[tw] - on[tw]) * rng.uniform(0.1, 1.0, m)[:, None]
            nd = _unit(tdir[tw] + rng.normal(0, 1.0, (m, 3)))
            parts.append(Part("mother_fern", foliage * rng.uniform(1.0, 1.3), p,
                              p + nd * rng.uniform(0.006, 0.016, m)[:, None],
                              np.full(m, rng.uniform(0.0003, 0.00045)), gloss=0.05))
    info = {"base": np.asarray(base, float), "top": stem[-1], "height": float(height), "base_radius": float(r0),
            "age": age}
    return parts, info

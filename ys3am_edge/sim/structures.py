"""Things in the background of a harvester's view, all as capsules: the greenhouse's arched steel
hoops and purlins, support poles with strings along the ridges, hoses in the furrows, and people
(legs, boots, a body) standing in a furrow. None of them is a spear; they occlude exactly as any
capsule does.

Each function returns `plants.Part` lists; the scene adds them (dropping any that would pass too
close to the camera).
"""

from __future__ import annotations

import numpy as np

from ys3am_edge.sim.environment import Environment
from ys3am_edge.sim.plants import Part
from ys3am_edge.sim.terrain import Terrain

RIDGE_PITCH = 1.2  # the terrain repeats mirrored: a ridge every 1.2 m across, furrows between


def _segments(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return points[:-1], points[1:]


def _steel(rng: np.random.Generator) -> tuple[np.ndarray, float]:
    kind = rng.random()
    if kind < 0.6:  # galvanised
        return np.array([0.36, 0.37, 0.38]) * rng.uniform(0.8, 1.15), 0.7
    if kind < 0.8:  # painted white
        return np.array([0.6, 0.6, 0.58]) * rng.uniform(0.85, 1.05), 0.4
    return np.array([0.25, 0.13, 0.07]) * rng.uniform(0.8, 1.2), 0.15  # rusty


def greenhouse_frame(rng: np.random.Generator, env: Environment, x_range: tuple[float, float]) -> list[Part]:
    """Arched hoops every 0.5-1.0 m (walls straight up to the eave, then the roof arc) and purlins
    along the roof, between x_range (clipped to the end walls)."""
    parts: list[Part] = []
    col, gloss = _steel(rng)
    r = rng.uniform(0.0095, 0.0125)
    inset = 0.015 + r
    x0, x1 = max(x_range[0], env.x_lo + 0.3), min(x_range[1], env.x_hi - 0.3)
    spacing = rng.uniform(0.5, 1.0)
    xs = np.arange(np.ceil(x0 / spacing) * spacing, x1, spacing)
    y_l, y_r = env.yc - env.half_width + inset, env.yc + env.half_width - inset
    # Arc from the left eave to the right eave on the circle of radius R - inset.
    a_l = np.arctan2(env.eave - env.zc, y_l - env.yc)
    a_r = np.arctan2(env.eave - env.zc, y_r - env.yc)
    ang = np.linspace(a_l, a_r, 14)
    rr = env.radius - inset
    arc_y, arc_z = env.yc + rr * np.cos(ang), env.zc + rr * np.sin(ang)
    prof = np.column_stack([np.concatenate([[y_l], arc_y, [y_r]]),
                            np.concatenate([[-0.35], arc_z, [-0.35]])])
    a_all, b_all = [], []
    for x in xs:
        pts = np.column_stack([np.full(len(prof), x), prof])
        a, b = _segments(pts)
        a_all.append(a)
        b_all.append(b)
    if a_all:
        a = np.vstack(a_all)
        parts.append(Part("greenhouse_hoop", col, a, np.vstack(b_all), np.full(len(a), r), gloss=gloss))
    # Purlins: along the ridge of the roof and a few points down each side.
    picks = [7] + list(rng.choice([2, 4, 10, 12], size=int(rng.integers(1, 4)), replace=False))
    for i in picks:
        yz = np.array([arc_y[i], arc_z[i] - 2 * r])
        pts = np.column_stack([np.linspace(x0, x1, 2), np.full(2, yz[0]), np.full(2, yz[1])])
        a, b = _segments(pts)
        parts.append(Part("greenhouse_hoop", col, a, b, np.full(len(a), r * 0.9), gloss=gloss))
    return parts


def support_poles(rng: np.random.Generator, terrain: Terrain, rows_y: list[float], x_range: tuple[float, float],
                  keep_clear: np.ndarray) -> list[Part]:
    """Posts along the ridges every 1.5-3.5 m holding two to four strings that keep the mother stalks
    upright (the usual support of mother-stalk cultivation)."""
    parts: list[Part] = []
    col, gloss = _steel(rng)
    wooden = rng.random() < 0.25
    if wooden:
        col, gloss = np.array([0.2, 0.14, 0.08]) * rng.uniform(0.8, 1.3), 0.05
    r = rng.uniform(0.017, 0.025) if wooden else rng.uniform(0.008, 0.016)
    twine = np.array([0.55, 0.55, 0.5]) if rng.random() < 0.6 else np.array([0.07, 0.16, 0.06])
    heights = np.sort(rng.uniform(0.35, 1.3, int(rng.integers(2, 5))))
    spacing = rng.uniform(1.5, 3.5)
    pole_h = max(heights[-1] + rng.uniform(0.1, 0.5), 1.0)
    for y_row in rows_y:
        for side in (-1, 1):
            y = y_row + side * rng.uniform(0.18, 0.3)
            xs = np.arange(x_range[0] + rng.uniform(0, spacing), x_range[1], spacing)
            xs = np.array([x for x in xs if len(keep_clear) == 0 or
                           np.min(np.hypot(keep_clear[:, 0] - x, keep_clear[:, 1] - y)) > 0.06])
            if len(xs) == 0:
                continue
            h, _, _ = terrain.sample(xs, np.full(len(xs), y))
            a = np.column_stack([xs, np.full(len(xs), y), h - 0.2])
            b = a + np.array([0.0, 0.0, pole_h + 0.2])
            parts.append(Part("pole", col, a, b, np.full(len(xs), r), gloss=gloss))
            if len(xs) >= 2:
                for z in heights:
                    pts = np.column_stack([xs, np.full(len(xs), y - side * r), h + z])
                    sa, sb = _segments(pts)
                    # A string sags a little between posts: one midpoint each span.
                    mid = 0.5 * (sa + sb) - np.array([0.0, 0.0, 0.015])
                    parts.append(Part("string", twine * rng.uniform(0.9, 1.1), np.vstack([sa, mid]),
                                      np.vstack([mid, sb]), np.full(2 * len(sa), rng.uniform(0.0008, 0.0015)),
                                      gloss=0.05))
    return parts


def furrow_hoses(rng: np.random.Generator, terrain: Terrain, x_range: tuple[float, float], rows_y: list[float]
                 ) -> list[Part]:
    """Irrigation hoses lying in the furrows, meandering, in the usual colours."""
    parts: list[Part] = []
    colours = [np.array([0.02, 0.02, 0.022]), np.array([0.03, 0.12, 0.04]), np.array([0.03, 0.06, 0.2]),
               np.array([0.45, 0.35, 0.03]), np.array([0.45, 0.12, 0.02])]
    for y_f in rows_y:
        if rng.random() < 0.5:
            continue
        r = rng.uniform(0.007, 0.012)
        xs = np.arange(x_range[0], x_range[1], 0.1)
        ys = y_f + rng.uniform(-0.15, 0.15) + 0.05 * np.sin(xs * rng.uniform(0.8, 3) + rng.uniform(0, 6)) + \
            0.02 * np.sin(xs * rng.uniform(5, 9))
        h, _, _ = terrain.sample(xs, ys)
        pts = np.column_stack([xs, ys, h + r * 0.9])
        a, b = _segments(pts)
        parts.append(Part("hose", colours[int(rng.integers(len(colours)))] * rng.uniform(0.8, 1.2), a, b,
                          np.full(len(a), r), gloss=0.45))
    return parts


def person(rng: np.random.Generator, terrain: Terrain, xy: np.ndarray, facing: float) -> list[Part]:
    """A worker standing in a furrow: rubber boots, trouser legs, a body and hanging arms (the head
    is rarely in a low camera's view but is there)."""
    trousers = [np.array([0.03, 0.04, 0.09]), np.array([0.12, 0.12, 0.12]), np.array([0.2, 0.17, 0.1]),
                np.array([0.02, 0.02, 0.02]), np.array([0.04, 0.08, 0.04])]
    boots = [np.array([0.7, 0.7, 0.68]), np.array([0.02, 0.02, 0.02]), np.array([0.03, 0.05, 0.15]),
             np.array([0.04, 0.1, 0.04]), np.array([0.5, 0.38, 0.02])]
    jackets = [np.array([0.05, 0.1, 0.3]), np.array([0.5, 0.5, 0.48]), np.array([0.35, 0.08, 0.05]),
               np.array([0.12, 0.16, 0.08]), np.array([0.45, 0.35, 0.1])]
    tro = trousers[int(rng.integers(len(trousers)))] * rng.uniform(0.8, 1.2)
    boot = boots[int(rng.integers(len(boots)))] * rng.uniform(0.85, 1.1)
    jacket = jackets[int(rng.integers(len(jackets)))] * rng.uniform(0.8, 1.2)
    fwd = np.array([np.cos(facing), np.sin(facing), 0.0])
    side = np.array([-fwd[1], fwd[0], 0.0])
    stance = rng.uniform(0.18, 0.36)
    hip_h = rng.uniform(0.82, 0.98)
    step = rng.uniform(-0.12, 0.12)
    boot_h = rng.uniform(0.25, 0.4)
    parts: list[Part] = []
    ground = []
    for k, s in enumerate((-0.5, 0.5)):
        foot = np.asarray(xy, float) + side[:2] * s * stance + fwd[:2] * (step if k else -step)
        g, _, _ = terrain.sample(np.array([foot[0]]), np.array([foot[1]]))
        gz = float(g[0])
        ground.append(gz)
        heel = np.array([foot[0], foot[1], gz + 0.045]) - fwd * 0.09
        toe = heel + fwd * rng.uniform(0.15, 0.19)
        ankle = heel + fwd * 0.04 + np.array([0, 0, 0.05])
        top = np.array([foot[0], foot[1], gz + boot_h]) - fwd * 0.03
        parts.append(Part("boot", boot, np.array([heel, ankle]), np.array([toe, top]),
                          np.array([0.047, 0.058]), gloss=0.55))
        hip = np.array([xy[0], xy[1], min(ground) + hip_h]) + side * s * 0.2
        knee = 0.5 * (top + hip) + fwd * rng.uniform(0.02, 0.08)
        parts.append(Part("person", tro, np.array([top, knee]), np.array([knee, hip]), np.array([0.062, 0.082]),
                          gloss=0.05))
    pelvis = np.array([xy[0], xy[1], min(ground) + hip_h])
    chest = pelvis + np.array([0, 0, 0.5]) + fwd * rng.uniform(0.0, 0.15)
    parts.append(Part("person", jacket, pelvis[None], chest[None], np.array([rng.uniform(0.15, 0.19)]), gloss=0.05))
    arms_a, arms_b = [], []
    for s in (-1, 1):
        sh = chest + side * s * 0.22
        hand = sh + np.array([0, 0, -rng.uniform(0.45, 0.6)]) + fwd * rng.uniform(0.0, 0.35)
        arms_a.append(sh)
        arms_b.append(hand)
    parts.append(Part("person", jacket * 0.95, np.array(arms_a), np.array(arms_b), np.full(2, 0.045), gloss=0.05))
    head = chest + np.array([0, 0, 0.3])
    parts.append(Part("person", np.array([0.3, 0.2, 0.14]), head[None], (head + np.array([0, 0, 0.04]))[None],
                      np.array([0.1]), gloss=0.1))
    return parts

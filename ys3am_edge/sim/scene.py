"""Random asparagus-bed scenes: spear clusters and distractors as capsule chains, with exact truth.

Everything here is in the world frame (X along the ridge, Y across, Z up, ridge top z = 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ys3am_edge.sim import plants, structures
from ys3am_edge.sim.camera import CameraPose, low_pose, steep_pose
from ys3am_edge.sim.environment import Environment, make_environment
from ys3am_edge.sim.raycast import Capsules, chain
from ys3am_edge.sim.terrain import Terrain, make_terrain

UP = np.array([0.0, 0.0, 1.0])

# Object kinds; the material decides the colour model in shading.py.
SPEAR, WEED, ROD, FERN, HOSE = "spear", "weed", "steel_rod", "mother_stem", "drip_hose"
MOTHER_FERN = "mother_fern"  # branches, branchlets and cladophylls of a mother stalk
NEGATIVE_KINDS = ("mother_stalk",)  # labelled as explicit negatives in the truth


@dataclass
class SceneObject:
    kind: str
    color: np.ndarray  # linear RGB base albedo
    spear: int = -1  # index into Scene.spears, -1 for distractors
    gloss: float = 0.0  # specular strength
    params: dict = field(default_factory=dict)
    negative: int = -1  # index into Scene.negatives (a mother stalk), -1 otherwise
    shadow: bool = True  # whether it casts a sun shadow (background structures do not)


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
class NegativeTruth:
    """A labelled non-spear (a mother stalk), world frame."""

    kind: str
    base: np.ndarray
    top: np.ndarray
    height: float
    base_radius: float
    age: float  # 0 fresh green .. 1 dry straw


@dataclass
class Scene:
    terrain: Terrain
    capsules: Capsules
    objects: list[SceneObject]
    spears: list[SpearTruth]
    cluster_centres: np.ndarray  # (C,3)
    cut_height: float
    pose: CameraPose | None = None
    view: str = "steep"
    environment: Environment | None = None
    negatives: list[NegativeTruth] = field(default_factory=list)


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


THIN_RADIUS_M = (0.004, 0.0065)  # base radius of a thin spear, the detector's weakest (docs/perception-field.md §20)


def make_spear(rng: np.random.Generator, base_xy: np.ndarray, terrain: Terrain, outward: np.ndarray,
               cluster: int, cut_height: float, thin_share: float = 0.0) -> tuple[SpearTruth, np.ndarray, np.ndarray]:
    """A spear from its base on the soil. Returns its truth and its render chain (points, radii).
    `thin_share`: the chance that its base radius is drawn from THIN_RADIUS_M instead (training sets;
    at 0 no extra random number is drawn, so every scene stays as it was)."""
    if rng.random() < 0.3:
        length = rng.uniform(0.05, 0.15)  # immature
    else:
        length = rng.uniform(0.15, 0.40)
    r0 = rng.uniform(0.004, 0.010) * (0.85 + 0.3 * min(length / 0.3, 1.0))
    r0 = float(np.clip(r0, 0.004, 0.010))
    if thin_share > 0 and rng.random() < thin_share:
        r0 = float(rng.uniform(*THIN_RADIUS_M))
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


class _Builder:
    """Collects objects and their capsules. Anything but a spear is dropped whole if one of its
    capsules would come within `clearance` of the camera (no branch grows through the lens)."""

    def __init__(self):
        self.objects: list[SceneObject] = []
        self.parts: list[Capsules] = []
        self.camera: np.ndarray | None = None
        self.clearance = 0.1
        self.dropped = 0

    def add(self, kind, color, pts, radii, gloss=0.0, s_start=0.0, **params) -> int:
        obj = len(self.objects)
        self.objects.append(SceneObject(kind, np.asarray(color, float), gloss=gloss, params=params))
        self.parts.append(chain(pts, radii, obj, s_start=s_start))
        return obj

    def clear_of_camera(self, a: np.ndarray, b: np.ndarray, r: np.ndarray) -> bool:
        """Clear of the camera position, or of every position of a moving camera's path ((K,3))."""
        if self.camera is None or len(a) == 0:
            return True
        ab = b - a
        ll = np.einsum("ij,ij->i", ab, ab) + 1e-12
        for cam in np.atleast_2d(self.camera):
            k = np.clip(np.einsum("ij,ij->i", cam - a, ab) / ll, 0, 1)
            d = np.linalg.norm(a + k[:, None] * ab - cam, axis=1) - r
            if not d.min() > self.clearance:
                return False
        return True

    def add_parts(self, items: list[plants.Part], negative: int = -1, shadow: bool = True) -> bool:
        """Add a group of parts (one plant, one person) all together, or none of it."""
        if not items or not all(self.clear_of_camera(p.a, p.b, np.asarray(p.r, float)) for p in items):
            self.dropped += 1
            return False
        for p in items:
            obj = len(self.objects)
            params = dict(p.params)
            self.objects.append(SceneObject(p.kind, np.asarray(p.color, float), gloss=p.gloss, params=params,
                                            negative=negative, shadow=shadow))
            a, b = np.asarray(p.a, float), np.asarray(p.b, float)
            length = np.linalg.norm(b - a, axis=1)
            s0 = p.s0 if p.s0 is not None else np.zeros(len(a))
            self.parts.append(Capsules(a, b, np.asarray(p.r, float), np.full(len(a), obj, int), s0, length))
        return True


def generate_scene(rng: np.random.Generator, cut_height: float, view: str = "steep",
                   rng_view: np.random.Generator | None = None, weather: str = "sunny",
                   greenhouse_prob: float = 0.65, half_fov_v_rad: float = 0.37,
                   camera_path: list[CameraPose] | None = None, thin_share: float = 0.0) -> Scene:
    """A random bed: spear clusters on a ridge, the camera (`view` "steep": the arm camera over
    the spears; "low": the harvester's camera looking across or along the ridge), the sky and
    greenhouse, and the distractors (weeds, rods, mother stalks, poles, hoses, people).
    `camera_path`: the poses of a moving camera (a sequence): the scene's pose is the middle one, and
    nothing but spears is placed within reach of any of them."""
    rng_view = rng_view if rng_view is not None else rng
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
    terrain = make_terrain(rng, keep_clear=bases, far=view == "low")
    build = _Builder()
    spears: list[SpearTruth] = []
    for p, ci in zip(bases, clusters):
        truth, pts, seg_r = make_spear(rng, p, terrain, p - centres[ci], ci, cut_height, thin_share)
        obj = build.add(SPEAR, _spear_color(rng), pts, seg_r, gloss=rng.uniform(0.2, 0.55), s_start=-0.025,
                        head_start=truth.head_start, length=truth.length,
                        bract_phase=float(rng.uniform(0, 2 * np.pi)), purple=float(rng.uniform(0.0, 1.0)),
                        pale=float(rng.uniform(0.02, 0.12)), bract_pitch=float(rng.uniform(0.03, 0.06)),
                        white=float(rng.uniform(0.0, 1.0)))
        build.objects[obj].spear = len(spears)
        spears.append(truth)
    centroid = np.mean([sp.axis[len(sp.axis) // 2] for sp in spears], axis=0)
    pose = low_pose(centroid, rng_view, half_fov_v_rad) if view == "low" else steep_pose(centroid, rng_view)
    build.camera = pose.position
    if camera_path:
        pose = camera_path[len(camera_path) // 2]
        build.camera = np.array([p.position for p in camera_path])
    env = make_environment(rng_view, weather, float(pose.position[1]), greenhouse_prob)
    centres3 = np.array([[c[0], c[1], 0.0] for c in centres])
    negatives: list[NegativeTruth] = []
    _add_distractors(rng, terrain, centres3, bases, build)
    _add_field(rng, terrain, centres3, bases, build, pose, env, view, negatives)
    return Scene(terrain=terrain, capsules=Capsules.concat(build.parts), objects=build.objects, spears=spears,
                 cluster_centres=centres3, cut_height=cut_height, pose=pose, view=view, environment=env,
                 negatives=negatives)


def _on_soil(terrain: Terrain, xy: np.ndarray, lift: float = 0.0) -> np.ndarray:
    xy = np.atleast_2d(xy)
    h, _, _ = terrain.sample(xy[:, 0], xy[:, 1])
    return np.column_stack([xy, h + lift])


def _add_distractors(rng, terrain, centres, bases, build: _Builder) -> None:
    def add(kind, color, pts, radii, gloss=0.0, **params):
        pts = np.asarray(pts, float)
        r = np.broadcast_to(np.asarray(radii, float), (len(pts) - 1,))
        if build.clear_of_camera(pts[:-1], pts[1:], r):
            build.add(kind, color, pts, radii, gloss=gloss, **params)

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
    # Drip irrigation tape lying along the ridge.
    if rng.random() < 0.5:
        y0 = rng.uniform(-0.15, 0.15)
        if not np.any(np.abs(centres[:, 1] - y0) < 0.03):
            xs = np.linspace(-1.2, 1.2, 25)
            ys = y0 + 0.01 * np.sin(xs * rng.uniform(2, 6) + rng.uniform(0, 6))
            r = 0.008
            pts = _on_soil(terrain, np.column_stack([xs, ys]), r)
            add(HOSE, [0.025, 0.025, 0.027], pts, np.full(len(xs) - 1, r), gloss=0.5)


def _add_field(rng, terrain, centres, bases, build: _Builder, pose: CameraPose, env: Environment, view: str,
               negatives: list[NegativeTruth]) -> None:
    """Mother stalks (near the spears and, in mother-stalk cultivation, in rows along every ridge),
    the greenhouse frame, poles and strings, hoses in the furrows and people."""
    cam = pose.position
    fwd = pose.rotation[:, 2].copy()
    fwd[2] = 0.0
    fwd = fwd / max(np.linalg.norm(fwd), 1e-9)
    # What the camera can see along the ridge: a few metres around it, more ahead.
    x_ahead = cam[0] + fwd[0] * 6.0
    x_range = (min(cam[0], x_ahead) - 1.5, max(cam[0], x_ahead) + 1.5)
    if view == "steep":
        x_range = (cam[0] - 2.0, cam[0] + 2.0)

    def stalk(xy, tall=(0.5, 1.9)):
        base = _on_soil(terrain, xy, 0.0)[0]
        dist = float(np.linalg.norm(base - cam))
        lod = 2 if dist < 1.3 else (1 if dist < 3.0 else 0)
        parts, info = plants.mother_stalk(rng, base, lod, tall)
        k = len(negatives)
        if build.add_parts(parts, negative=k, shadow=dist < 2.5):
            negatives.append(NegativeTruth("mother_stalk", info["base"], info["top"], info["height"],
                                           info["base_radius"], info["age"]))

    def clear_of_spears(xy, d=0.025):
        return len(bases) == 0 or float(np.min(np.linalg.norm(bases - xy, axis=1))) > d

    # Mother stalks among the spears: the false alarm a harvester meets most.
    if rng.random() < 0.85:
        for _ in range(int(rng.integers(1, 5))):
            c = centres[rng.integers(len(centres))][:2]
            for _ in range(10):
                ang = rng.uniform(0, 2 * np.pi)
                xy = c + rng.uniform(0.03, 0.25) * np.array([np.cos(ang), np.sin(ang)])
                if clear_of_spears(xy):
                    stalk(xy)
                    break
    rows_y = [k * structures.RIDGE_PITCH for k in range(-3, 4)]
    furrows_y = [(k + 0.5) * structures.RIDGE_PITCH for k in range(-3, 3)]
    if env.greenhouse:
        lo, hi = env.yc - env.half_width + 0.3, env.yc + env.half_width - 0.3
        rows_y = [y for y in rows_y if lo < y < hi]
        furrows_y = [y for y in furrows_y if lo < y < hi]
    else:
        rows_y = [y for y in rows_y if abs(y - cam[1]) < 3.0]
        furrows_y = [y for y in furrows_y if abs(y - cam[1]) < 3.0]
    # Mother-stalk cultivation: a row of stalks along every ridge.
    if rng.random() < 0.45:
        spacing = rng.uniform(0.25, 0.5)
        for y_row in rows_y:
            for x in np.arange(x_range[0] + rng.uniform(0, spacing), x_range[1], spacing):
                xy = np.array([x + rng.normal(0, 0.05), y_row + rng.normal(0, 0.06)])
                if abs(y_row) < 0.01 and (abs(xy[0]) < 0.3 or not clear_of_spears(xy, 0.05)):
                    continue  # near the clusters the stalks drawn above stand
                if (xy - cam[:2]) @ fwd[:2] < -0.3:
                    continue  # behind the camera
                stalk(xy, (0.8, 1.9))
    if env.greenhouse:
        build.add_parts(structures.greenhouse_frame(rng, env, x_range), shadow=False)
    if rng.random() < 0.55:
        for part in structures.support_poles(rng, terrain, rows_y, x_range, bases):
            build.add_parts([part], shadow=False)
    for part in structures.furrow_hoses(rng, terrain, x_range, furrows_y):
        build.add_parts([part], shadow=False)
    # People standing in a furrow ahead of the camera.
    if furrows_y and rng.random() < (0.45 if view == "low" else 0.12):
        for _ in range(int(rng.integers(1, 3))):
            yaw = np.arctan2(fwd[1], fwd[0]) + np.deg2rad(rng.uniform(-28, 28))
            d = rng.uniform(1.2, 5.0)
            p = cam[:2] + d * np.array([np.cos(yaw), np.sin(yaw)])
            p[1] = min(furrows_y, key=lambda y: abs(y - p[1])) + rng.uniform(-0.1, 0.1)
            if np.linalg.norm(p - cam[:2]) < 0.9 or np.linalg.norm(p - centres[0][:2]) < 0.5:
                continue
            build.add_parts(structures.person(rng, terrain, p, rng.uniform(0, 2 * np.pi)), shadow=False)

"""Render one simulated D435i frame of an asparagus bed, with its exact ground truth.

`render_frame(seed, index, settings)` is a pure function of its arguments: frame `index` of `seed`
is the same bytes on every run and in any worker process (independent generator streams are
spawned from (seed, index) for the scene, the light, the sensors and the augmentations).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from ys3am_edge.config import WEATHERS, DepthSensorConfig
from ys3am_edge.sim import scene as scn
from ys3am_edge.sim.augment import augment
from ys3am_edge.sim.camera import CameraPose, d435i_color_intrinsics, look_at_pose, pixel_rays, project
from ys3am_edge.sim.depth_model import apply_d435i
from ys3am_edge.sim.raycast import cast_orthographic, cast_perspective, split_long
from ys3am_edge.sim.shading import irradiance, make_lighting, sensor, shade, spear_albedo
from ys3am_edge.types import Intrinsics

DEPTH_TRUE_SCALE = 1e-4  # metres per unit of the noise-free depth PNG (0.1 mm, up to 6.5 m)
MAX_PIECE_M = 0.04  # longer capsule segments are split for tight screen boxes


@dataclass(frozen=True)
class RenderSettings:
    weather: str = "mixed"
    resolution: str = "640x480"
    cut_height_m: float = 0.02
    augment: tuple[str, ...] = ()
    augment_prob: float = 0.5
    depth: DepthSensorConfig = field(default_factory=DepthSensorConfig)

    def weather_of(self, index: int) -> str:
        return WEATHERS[index % len(WEATHERS)] if self.weather == "mixed" else self.weather


@dataclass
class SimFrame:
    index: int
    seed: int
    weather: str
    intrinsics: Intrinsics
    pose: CameraPose
    color: np.ndarray  # uint8 HxWx3 RGB
    depth: np.ndarray  # uint16 HxW, 1 mm units, as the D435i would give it
    depth_true: np.ndarray  # float32 HxW metres, noise-free, inf where nothing (sky)
    labels: np.ndarray  # uint16 HxW, 0 background, k = spear k (1-based)
    truth: dict  # JSON-ready ground truth, camera frame
    timing_ms: dict


def _camera_frame_caps(scene: scn.Scene, pose: CameraPose):
    return scene.capsules.transformed(pose.rotation.T, -pose.position @ pose.rotation)


def render_frame(seed: int, index: int, settings: RenderSettings = RenderSettings()) -> SimFrame:
    timing: dict[str, float] = {}
    t0 = time.perf_counter()

    def lap(name):
        nonlocal t0
        t1 = time.perf_counter()
        timing[name] = round((t1 - t0) * 1000.0, 3)
        t0 = t1

    ss = np.random.SeedSequence([int(seed), int(index)])
    rng_scene, rng_light, rng_sensor, rng_aug = (np.random.default_rng(s) for s in ss.spawn(4))
    weather = settings.weather_of(index)
    intr = d435i_color_intrinsics(settings.resolution)
    W, H = intr.width, intr.height
    scene = scn.generate_scene(rng_scene, settings.cut_height_m)
    centroid = np.mean([sp.axis[len(sp.axis) // 2] for sp in scene.spears], axis=0)
    pose = look_at_pose(centroid + np.array([0, 0, rng_scene.uniform(-0.03, 0.05)]),
                        distance_m=rng_scene.uniform(0.3, 0.8), pitch_rad=np.deg2rad(rng_scene.uniform(35, 75)),
                        yaw_rad=rng_scene.uniform(0, 2 * np.pi), roll_rad=np.deg2rad(rng_scene.uniform(-4, 4)))
    lap("scene")

    # -- geometry: soil by Newton on the heightfield, capsules exactly -----------------------
    rays_c = pixel_rays(intr)
    rays_w = (rays_c.reshape(-1, 3) @ pose.rotation.T.astype(np.float32)).reshape(H, W, 3)
    t_soil, soil_normal_half = scene.terrain.intersect(pose.position, rays_w)
    lap("soil")
    caps_c = _camera_frame_caps(scene, pose)
    pieces, parent, w0, ws = split_long(caps_c, MAX_PIECE_M)
    cast = cast_perspective(pieces, intr.fx, intr.fy, intr.ppx, intr.ppy, W, H)
    lap("capsules")

    t_caps = cast.t.reshape(H, W)
    front = t_caps < t_soil
    z_true = np.where(front, t_caps, t_soil).astype(np.float32)
    flat_front = front.reshape(-1)
    ci = np.flatnonzero(flat_front)  # pixels where a capsule is the nearest surface
    piece = cast.seg[ci]
    seg_ci = parent[piece]  # capsule segment (not piece) and position along it, per such pixel
    w_ci = w0[piece] + ws[piece] * cast.w[ci]
    caps_obj = scene.capsules.obj
    obj = np.full(H * W, -1, np.int64)
    obj[ci] = caps_obj[seg_ci]
    kinds = np.array([o.kind for o in scene.objects])
    spear_of = np.array([o.spear for o in scene.objects] + [-1])
    labels = (spear_of[obj] + 1).astype(np.uint16).reshape(H, W)

    # -- shading: soil light at half resolution (it varies slowly; the albedo carries the detail),
    # capsules at full resolution ------------------------------------------------------------
    light = make_lighting(weather, rng_light)
    R32 = pose.rotation.astype(np.float32)
    cam = pose.position.astype(np.float32)
    sky = ~np.isfinite(z_true.reshape(-1))
    z_img = np.where(np.isfinite(z_true), z_true, 0.0).astype(np.float32)
    P_w_img = rays_w * z_img[..., None] + cam
    albedo = scene.terrain.albedo_at(P_w_img[..., 0], P_w_img[..., 1])
    shadows = ShadowMap(scene, light.sun_dir_w)
    t_half = t_soil[::2, ::2]
    P_half = (rays_w[::2, ::2] * np.where(np.isfinite(t_half), t_half, 0)[..., None] + cam).reshape(-1, 3)
    n_half = soil_normal_half.reshape(-1, 3)
    irr_half = irradiance(n_half, _soften(shadows.lit(P_half, n_half), light), light)
    irr = cv2.resize(irr_half.reshape(t_half.shape + (3,)), (W, H), interpolation=cv2.INTER_LINEAR)
    rad = albedo * irr.reshape(-1, 3)
    radius = np.zeros(H * W, np.float32)
    if len(ci):
        P_c = rays_c.reshape(-1, 3)[ci] * z_img.reshape(-1)[ci][:, None]
        cs, cw = seg_ci, w_ci.astype(np.float32)
        A = caps_c.a[cs].astype(np.float32)
        D = (caps_c.b[cs] - caps_c.a[cs]).astype(np.float32)
        # Smooth shading: inside a chain the normal is taken perpendicular to the segment's line,
        # so the small radius steps at joints do not show as rings; the chain's two end caps (the
        # apex, the buried stub) keep their true spherical normals.
        last = np.append(caps_obj[1:] != caps_obj[:-1], True)
        first = np.insert(caps_obj[1:] != caps_obj[:-1], 0, True)
        w_line = np.einsum("ij,ij->i", P_c - A, D) / np.einsum("ij,ij->i", D, D)
        w_line = np.where((last[cs] & (w_line > 1)) | (first[cs] & (w_line < 0)), cw, w_line)
        n = P_c - (A + w_line[:, None] * D)
        n /= np.sqrt(np.einsum("ij,ij->i", n, n))[:, None] + np.float32(1e-12)
        radius[ci] = caps_c.r[cs]
        objs = caps_obj[cs]
        alb = np.array([o.color for o in scene.objects], np.float32)[objs]
        gloss = np.array([o.gloss for o in scene.objects], np.float32)[objs]
        is_spear = kinds[objs] == scn.SPEAR
        if is_spear.any():
            sseg = cs[is_spear]
            s_arc = (scene.capsules.s0[sseg] + cw[is_spear] * scene.capsules.length[sseg]).astype(np.float32)
            axis_dir = D[is_spear] / np.sqrt(np.einsum("ij,ij->i", D[is_spear], D[is_spear]))[:, None]
            ref = np.cross(axis_dir, R32.T @ np.array([1.0, 0.0, 0.0], np.float32))
            ref /= np.sqrt(np.einsum("ij,ij->i", ref, ref))[:, None] + np.float32(1e-12)
            ref2 = np.cross(axis_dir, ref)
            nk = n[is_spear]
            theta = np.arctan2(np.einsum("ij,ij->i", nk, ref2), np.einsum("ij,ij->i", nk, ref))
            params = np.array([[o.params.get(key, 0.0) for key in ("head_start", "length", "bract_phase", "purple")]
                               for o in scene.objects], np.float32)[objs[is_spear]]
            alb[is_spear] = spear_albedo(alb[is_spear], s_arc, theta, *params.T)
        other = ~is_spear
        if other.any():  # a little variation so distractors are not flat paint
            alb[other] *= (1.0 + 0.08 * np.sin(P_c[other, 1] * np.float32(900.0)))[:, None]
        n_w = n @ R32.T
        P_w = P_w_img.reshape(-1, 3)[ci]
        rad[ci] = shade(alb, n_w, gloss, _soften(shadows.lit(P_w, n_w), light), light, P_w, cam)
    lap("shadows")
    rad[sky] = np.array([0.75, 0.82, 1.0], np.float32) * light.sky_rgb.astype(np.float32) * 1.5
    color, saturated = sensor(rad.reshape(H, W, 3), light, rng_sensor)
    lap("shading")

    z_inf = z_true
    depth = apply_d435i(z_inf, radius.reshape(H, W), obj.reshape(H, W).astype(np.int32), saturated, weather == "sunny",
                        intr.fx, settings.depth, rng_sensor, intr.depth_scale)
    lap("depth")
    applied = []
    if settings.augment:
        color, applied = augment(color, z_inf, list(settings.augment), settings.augment_prob, rng_aug)
    lap("augment")
    truth = _truth(scene, pose, intr, labels, cast, parent, w0, ws, weather, seed, index, light, applied,
                   settings)
    lap("truth")
    return SimFrame(index=index, seed=seed, weather=weather, intrinsics=intr, pose=pose, color=color, depth=depth,
                    depth_true=z_inf, labels=labels, truth=truth, timing_ms=timing)


def _soften(lit: np.ndarray, light) -> np.ndarray:
    # Overcast: what little direct light there is still leaves faint shadows.
    return lit if light.hard_shadows else np.float32(0.5) + np.float32(0.5) * lit


class ShadowMap:
    """Orthographic depth map of the capsules seen from the sun (soil casts no shadows). A point is
    lit when nothing in the map is nearer the sun than the point itself, less a small bias."""

    TEXEL = 0.003  # 3 mm: sharp enough for sun shadows at 0.3-0.8 m, and cheap
    FAR = 2.5  # the map plane sits this far towards the sun from the scene centre

    def __init__(self, scene: scn.Scene, sun_w: np.ndarray, half_extent: float = 0.7):
        L = sun_w / np.linalg.norm(sun_w)
        e1 = np.cross(L, [0.0, 0.0, 1.0])
        e1 = e1 / np.linalg.norm(e1) if np.linalg.norm(e1) > 1e-6 else np.array([1.0, 0.0, 0.0])
        e2 = np.cross(L, e1)
        self.L = L
        self.centre = np.array([*scene.cluster_centres[:, :2].mean(axis=0), 0.0])
        self.basis = np.stack([e1, e2, L], axis=1).astype(np.float32)  # columns
        caps = scene.capsules
        self.occ = None
        if len(caps) == 0:
            return
        ends = np.vstack([caps.a, caps.b]) - self.centre
        rmax = float(caps.r.max())
        ca, cb = ends @ e1, ends @ e2
        self.lo_a = max(float(ca.min()) - rmax, -half_extent)
        self.lo_b = max(float(cb.min()) - rmax, -half_extent)
        hi_a = min(float(ca.max()) + rmax, half_extent)
        hi_b = min(float(cb.max()) + rmax, half_extent)
        if hi_a <= self.lo_a or hi_b <= self.lo_b:
            return
        self.w = int(np.ceil((hi_a - self.lo_a) / self.TEXEL)) + 1
        self.h = int(np.ceil((hi_b - self.lo_b) / self.TEXEL)) + 1
        origin = self.centre + self.lo_a * e1 + self.lo_b * e2 + self.FAR * L
        pieces, _, _, _ = split_long(caps, MAX_PIECE_M)
        # Thin casters are widened to a texel so their shadows are lines, not dotted lines (the
        # sun's half-degree disc blurs a 1 mm branch's shadow over a few mm anyway).
        pieces.r = np.maximum(pieces.r, 0.6 * self.TEXEL)
        res = cast_orthographic(pieces, origin, e1, e2, -L, self.TEXEL, self.w, self.h)
        self.occ = res.t.reshape(self.h, self.w).astype(np.float32)

    def lit(self, P_w: np.ndarray, n_w: np.ndarray) -> np.ndarray:
        """1 where the sun sees the world point, 0 where a capsule is in the way."""
        lit = np.ones(len(P_w), np.float32)
        if self.occ is None or len(P_w) == 0:
            return lit
        rel = (P_w - self.centre.astype(np.float32)) @ self.basis  # (a, b, height along L)
        inv = np.float32(1.0 / self.TEXEL)
        # Truncating a shifted value rounds to nearest for the non-negative indices that matter;
        # anything outside the map stays lit.
        iu = ((rel[:, 0] - np.float32(self.lo_a - 0.5 * self.TEXEL)) * inv).astype(np.int32)
        iv = ((rel[:, 1] - np.float32(self.lo_b - 0.5 * self.TEXEL)) * inv).astype(np.int32)
        inside = np.flatnonzero((iu >= 0) & (iu < self.w) & (iv >= 0) & (iv < self.h))
        # Bias against self-shadowing: a constant plus more where the sun grazes the surface.
        graze = np.float32(1.0) - np.abs(n_w[inside] @ self.L.astype(np.float32))
        depth = np.float32(self.FAR) - rel[inside, 2]
        lit[inside] = self.occ[iv[inside], iu[inside]] >= depth - np.float32(0.004) * (1 + graze)
        return lit


def _boxes(masks: np.ndarray) -> tuple[list[list[float] | None], np.ndarray]:
    """Boxes [x0, y0, x1, y1] (x1, y1 exclusive; None if empty) and pixel counts of K masks (K,H,W)."""
    rows, cols = masks.any(axis=2), masks.any(axis=1)
    counts = masks.reshape(len(masks), -1).sum(axis=1)
    boxes = []
    for r, c in zip(rows, cols):
        ys, xs = np.flatnonzero(r), np.flatnonzero(c)
        boxes.append(None if len(xs) == 0 else [float(xs[0]), float(ys[0]), float(xs[-1] + 1), float(ys[-1] + 1)])
    return boxes, counts


def _seen_near(labels: np.ndarray, uv: np.ndarray, label: int, radius: int = 2) -> bool:
    """Whether `label` is visible within `radius` pixels of pixel position uv."""
    H, W = labels.shape
    u, v = int(round(uv[0])), int(round(uv[1]))
    if not (0 <= u < W and 0 <= v < H):
        return False
    return bool((labels[max(v - radius, 0):v + radius + 1, max(u - radius, 0):u + radius + 1] == label).any())


def _r(v, nd=6):
    return [round(float(x), nd) for x in np.ravel(v)]


def _truth(scene, pose, intr, labels, cast, parent, w0, ws, weather, seed, index, light, applied, settings):
    H, W = labels.shape
    caps = scene.capsules
    # Amodal (occlusion-free) pixels of each spear's above-ground part, from every hitting pair.
    pseg = parent[cast.pair_seg]
    pw = w0[cast.pair_seg] + ws[cast.pair_seg] * cast.pair_w
    s = caps.s0[pseg] + pw * caps.length[pseg]
    spear_of = np.array([o.spear for o in scene.objects])
    psp = spear_of[caps.obj[pseg]]
    keep = (psp >= 0) & (s >= 0.0)
    # Visible pixels always count as amodal too (where the soil dips below a base, a sliver of the
    # buried stub can show).
    n = len(scene.spears)
    lab = labels.reshape(-1).astype(np.int64)
    vis_pix = np.flatnonzero(lab)
    visible = np.zeros((n, H * W), bool)
    visible[lab[vis_pix] - 1, vis_pix] = True
    amodal = visible.copy()
    amodal[psp[keep], cast.pair_pix[keep]] = True
    vis_boxes, vis_counts = _boxes(visible.reshape(n, H, W))
    am_boxes, am_counts = _boxes(amodal.reshape(n, H, W))
    spears = []
    for k, sp in enumerate(scene.spears):
        vis, am = int(vis_counts[k]), int(am_counts[k])
        amodal_box = am_boxes[k]
        axis_c = pose.to_camera(sp.axis)
        base_visible, tip_visible = (_seen_near(labels, project(axis_c[[j]], intr)[0], k + 1) for j in (0, -1))
        spears.append({
            "id": k + 1,
            "cluster": sp.cluster,
            "visible_box": vis_boxes[k],
            "amodal_box": amodal_box,
            "visible_pixels": vis,
            "amodal_pixels": am,
            "visible_fraction": round(min(vis / am, 1.0), 6) if am else 0.0,
            "axis_m": [_r(p) for p in axis_c],
            "radius_m": _r(sp.radius),
            "base_m": _r(axis_c[0]),
            "tip_m": _r(axis_c[-1]),
            "length_m": round(float(np.sum(np.linalg.norm(np.diff(sp.axis, axis=0), axis=1))), 6),
            "base_visible": base_visible,
            "tip_visible": tip_visible,
            "cut_point_m": _r(pose.to_camera(sp.cut_point[None])[0]),
            "cut_height_m": scene.cut_height,
        })
    soil_plane = pose.plane_to_camera(np.array([0.0, 0.0, 1.0]), 0.0)
    distractors: dict[str, int] = {}
    for o in scene.objects:
        if o.kind != scn.SPEAR:
            distractors[o.kind] = distractors.get(o.kind, 0) + 1
    return {
        "frame": index,
        "seed": seed,
        "weather": weather,
        "resolution": settings.resolution,
        "intrinsics": intr.to_dict(),
        "depth_true_scale": DEPTH_TRUE_SCALE,
        "frame_id": "camera_color_optical_frame",
        "camera_pose": {
            "world_from_camera": [_r(row) for row in pose.world_from_camera],
            "height_m": round(float(pose.position[2]), 6),
            "pitch_deg": round(float(np.rad2deg(pose.pitch_rad)), 4),
            "distance_m": round(pose.distance_m, 6),
            "world": "x along the ridge, y across, z up; ridge top z = 0",
        },
        "soil_plane": _r(soil_plane),
        "gravity": _r(pose.rotation.T @ np.array([0.0, 0.0, -1.0])),
        "sun_direction": _r(pose.rotation.T @ light.sun_dir_w),
        "augmentations": applied,
        "distractors": distractors,
        "spears": spears,
    }

"""Render one simulated D435i frame of an asparagus bed, with its exact ground truth.

`render_frame(seed, index, settings)` is a pure function of its arguments: frame `index` of `seed`
is the same bytes on every run and in any worker process (independent generator streams are
spawned from (seed, index) for the scene, the light, the sensors and the augmentations).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ys3am_edge.config import WEATHERS, DepthSensorConfig
from ys3am_edge.sim import scene as scn
from ys3am_edge.sim.augment import augment
from ys3am_edge.sim.camera import CameraPose, d435i_color_intrinsics, look_at_pose, pixel_rays, project
from ys3am_edge.sim.depth_model import apply_d435i
from ys3am_edge.sim.raycast import cast_orthographic, cast_perspective, split_long
from ys3am_edge.sim.shading import make_lighting, sensor, shade, spear_albedo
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
    t_soil, soil_normal_w = scene.terrain.intersect(pose.position, rays_w)
    lap("soil")
    caps_c = _camera_frame_caps(scene, pose)
    pieces, parent, w0, ws = split_long(caps_c, MAX_PIECE_M)
    cast = cast_perspective(pieces, intr.fx, intr.fy, intr.ppx, intr.ppy, W, H)
    lap("capsules")

    t_caps = cast.t.reshape(H, W)
    front = t_caps < t_soil
    z_true = np.where(front, t_caps, t_soil).astype(np.float64)
    flat_front = front.reshape(-1)
    seg_piece = cast.seg
    seg = np.where(seg_piece >= 0, parent[np.maximum(seg_piece, 0)], -1)
    w_seg = np.where(seg_piece >= 0, w0[np.maximum(seg_piece, 0)] + ws[np.maximum(seg_piece, 0)] * cast.w, 0)
    caps_obj = scene.capsules.obj
    obj = np.where(flat_front, caps_obj[np.maximum(seg, 0)], -1)
    kinds = np.array([o.kind for o in scene.objects] + ["soil"])
    spear_of = np.array([o.spear for o in scene.objects] + [-1])
    labels = np.where(obj >= 0, spear_of[obj] + 1, 0).astype(np.uint16).reshape(H, W)

    # -- shading (float32, whole image; the few sky pixels are overwritten at the end) -------
    light = make_lighting(weather, rng_light)
    R = pose.rotation
    R32 = R.astype(np.float32)
    sky = ~np.isfinite(z_true.reshape(-1))
    z_img = np.where(np.isfinite(z_true), z_true, 0.0).astype(np.float32)
    P_w_img = (rays_w * z_img[..., None]) + pose.position.astype(np.float32)
    P_w = P_w_img.reshape(-1, 3)
    P_c = (rays_c * z_img[..., None]).reshape(-1, 3)
    albedo = scene.terrain.albedo_at(P_w_img[..., 0], P_w_img[..., 1])
    normal_w = soil_normal_w.reshape(-1, 3)
    gloss = np.zeros(H * W, np.float32)
    radius = np.zeros(H * W, np.float32)
    ci = np.flatnonzero(flat_front)
    if len(ci):
        cs, cw = seg[ci], w_seg[ci].astype(np.float32)
        A = caps_c.a[cs].astype(np.float32)
        D = (caps_c.b[cs] - caps_c.a[cs]).astype(np.float32)
        n = P_c[ci] - (A + cw[:, None] * D)
        n /= np.sqrt(np.einsum("ij,ij->i", n, n))[:, None] + np.float32(1e-12)
        normal_w[ci] = n @ R32.T
        radius[ci] = caps_c.r[cs]
        objs = caps_obj[cs]
        albedo[ci] = np.array([o.color for o in scene.objects], np.float32)[objs]
        gloss[ci] = np.array([o.gloss for o in scene.objects], np.float32)[objs]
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
            k = ci[is_spear]
            albedo[k] = spear_albedo(albedo[k], s_arc, theta, *params.T)
        other = ci[~is_spear]
        if len(other):  # a little variation so distractors are not flat paint
            albedo[other] *= (1.0 + 0.08 * np.sin(P_c[other, 1] * np.float32(900.0)))[:, None]
    lit = _sun_shadow(scene, light.sun_dir_w, P_w, normal_w)
    # Overcast: what little direct light there is still leaves faint shadows.
    shadow = lit if light.hard_shadows else np.float32(0.5) + np.float32(0.5) * lit
    lap("shadows")
    rad = shade(albedo, normal_w, gloss, shadow, light, P_w, pose.position)
    rad[sky] = np.array([0.75, 0.82, 1.0], np.float32) * light.sky_rgb.astype(np.float32) * 1.5
    color, saturated = sensor(rad.reshape(H, W, 3), light, rng_sensor)
    lap("shading")

    z_inf = np.where(np.isfinite(z_true), z_true, np.inf).astype(np.float32)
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


def _sun_shadow(scene: scn.Scene, sun_w: np.ndarray, P_w: np.ndarray, n_w: np.ndarray) -> np.ndarray:
    """1 where the sun sees the point, 0 where a capsule is in the way (orthographic shadow map
    over the region where casters and seen points overlap; soil does not cast shadows)."""
    L = sun_w / np.linalg.norm(sun_w)
    e1 = np.cross(L, [0.0, 0.0, 1.0])
    e1 = e1 / np.linalg.norm(e1) if np.linalg.norm(e1) > 1e-6 else np.array([1.0, 0.0, 0.0])
    e2 = np.cross(L, e1)
    lit = np.ones(len(P_w), np.float32)
    caps = scene.capsules
    if len(caps) == 0 or len(P_w) == 0:
        return lit
    centre = np.array([*scene.cluster_centres[:, :2].mean(axis=0), 0.0])
    basis = np.stack([e1, e2, L], axis=1).astype(np.float32)  # columns
    rel = (P_w - centre.astype(np.float32)) @ basis  # (a, b, height along L)
    ends = np.vstack([caps.a, caps.b]) - centre
    ca, cb = ends @ e1, ends @ e2
    rmax = float(caps.r.max())
    texel = 0.002
    lo_a = max(float(rel[:, 0].min()), float(ca.min()) - rmax, -0.7)
    hi_a = min(float(rel[:, 0].max()), float(ca.max()) + rmax, 0.7)
    lo_b = max(float(rel[:, 1].min()), float(cb.min()) - rmax, -0.7)
    hi_b = min(float(rel[:, 1].max()), float(cb.max()) + rmax, 0.7)
    if hi_a <= lo_a or hi_b <= lo_b:
        return lit
    w = int(np.ceil((hi_a - lo_a) / texel)) + 1
    h = int(np.ceil((hi_b - lo_b) / texel)) + 1
    far = 2.5
    origin = centre + lo_a * e1 + lo_b * e2 + far * L
    pieces, _, _, _ = split_long(caps, MAX_PIECE_M)
    occ = cast_orthographic(pieces, origin, e1, e2, -L, texel, w, h).t.reshape(h, w).astype(np.float32)
    # Truncation of a shifted value is a cheaper round-to-nearest for the non-negative indices
    # that matter; anything outside the map stays lit.
    iu = ((rel[:, 0] - np.float32(lo_a - 0.5 * texel)) * np.float32(1.0 / texel)).astype(np.int32)
    iv = ((rel[:, 1] - np.float32(lo_b - 0.5 * texel)) * np.float32(1.0 / texel)).astype(np.int32)
    inside = np.flatnonzero((iu >= 0) & (iu < w) & (iv >= 0) & (iv < h))
    # Bias against self-shadowing: a constant plus more where the sun grazes the surface.
    graze = np.float32(1.0) - np.abs(n_w[inside] @ L.astype(np.float32))
    lit[inside] = occ[iv[inside], iu[inside]] >= (far - rel[inside, 2]) - np.float32(0.004) * (1 + graze)
    return lit


def _box(mask: np.ndarray) -> list[float] | None:
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    return [float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)]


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
    lab = labels.reshape(-1).astype(np.int64)
    vis_pix = np.flatnonzero(lab)
    key = np.unique(np.concatenate([psp[keep].astype(np.int64) * (H * W) + cast.pair_pix[keep],
                                    (lab[vis_pix] - 1) * (H * W) + vis_pix]))
    key_sp, key_pix = key // (H * W), key % (H * W)
    vis_counts = np.bincount(labels.reshape(-1), minlength=len(scene.spears) + 1)
    spears = []
    for k, sp in enumerate(scene.spears):
        am = key_pix[key_sp == k]
        amodal_box = None
        if len(am):
            ys, xs = am // W, am % W
            amodal_box = [float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)]
        vis = int(vis_counts[k + 1])
        axis_c = pose.to_camera(sp.axis)
        base_px = project(axis_c[:1], intr)[0]
        bu, bv = int(round(base_px[0])), int(round(base_px[1]))
        base_visible = False
        if 0 <= bu < W and 0 <= bv < H:
            win = labels[max(bv - 2, 0):bv + 3, max(bu - 2, 0):bu + 3]
            base_visible = bool((win == k + 1).any())
        spears.append({
            "id": k + 1,
            "cluster": sp.cluster,
            "visible_box": _box(labels == k + 1),
            "amodal_box": amodal_box,
            "visible_pixels": vis,
            "amodal_pixels": int(len(am)),
            "visible_fraction": round(min(vis / len(am), 1.0), 6) if len(am) else 0.0,
            "axis_m": [_r(p) for p in axis_c],
            "radius_m": _r(sp.radius),
            "base_m": _r(axis_c[0]),
            "tip_m": _r(axis_c[-1]),
            "length_m": round(float(np.sum(np.linalg.norm(np.diff(sp.axis, axis=0), axis=1))), 6),
            "base_visible": base_visible,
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

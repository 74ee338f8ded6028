"""Render one simulated D435i frame of an asparagus bed, with its exact ground truth.

`render_frame(seed, index, settings)` is a pure function of its arguments: frame `index` of `seed`
is the same bytes on every run and in any worker process (independent generator streams are
spawned from (seed, index) for the scene, the light, the sensors and the augmentations).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from ys3am_edge.config import WEATHERS, DepthSensorConfig
from ys3am_edge.sim import scene as scn
from ys3am_edge.sim.augment import augment
from ys3am_edge.sim.camera import CameraPose, d435i_color_intrinsics, pixel_rays, project
from ys3am_edge.sim.depth_model import apply_d435i
from ys3am_edge.sim.raycast import Capsules, cast_orthographic, cast_perspective, split_long
from ys3am_edge.sim.shading import irradiance, make_lighting, sensor, shade, spear_albedo, stalk_albedo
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
    # Share of frames seen by the harvester's low camera (0.2-0.5 m over the ridge, 10-40 deg down,
    # sky in view); the rest are the steep arm-camera views. The CLI's default is 0.4.
    low_view_fraction: float = 0.0
    greenhouse_prob: float = 0.65  # share of frames inside a film greenhouse (else open field)
    thin_spear_share: float = 0.0  # chance a spear's base radius is 4-6.5 mm instead of the usual draw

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
    negatives: np.ndarray | None = None  # uint16 HxW, 0 none, k = truth["negatives"][k-1] (mother stalks)
    view: str = "steep"


T_FAR = 25.0  # low views: the soil is followed this far (m); beyond it a flat far ground
Z_FAR = -0.09  # its height: between ridge top and furrow floor


def _camera_frame_caps(scene: scn.Scene, pose: CameraPose):
    return scene.capsules.transformed(pose.rotation.T, -pose.position @ pose.rotation)


def _backlight(light, pose: CameraPose, rng: np.random.Generator):
    """The sun ahead of a low camera, low in the sky: the harvester looking into the light."""
    fwd = pose.rotation[:, 2]
    yaw = np.arctan2(fwd[1], fwd[0]) + np.deg2rad(rng.uniform(-35, 35))
    lo, hi = (3.0, 14.0) if light.weather == "low-light" else (5.0, 30.0)
    el = np.deg2rad(rng.uniform(lo, hi))
    return replace(light, sun_dir_w=np.array([np.cos(el) * np.cos(yaw), np.cos(el) * np.sin(yaw), np.sin(el)]))


def _axis_angle(n: np.ndarray, D: np.ndarray, R32: np.ndarray) -> np.ndarray:
    """Angle of surface normals about their segment's axis (for patterns that go round a stem)."""
    axis_dir = D / np.sqrt(np.einsum("ij,ij->i", D, D))[:, None]
    ref = np.cross(axis_dir, R32.T @ np.array([1.0, 0.0, 0.0], np.float32))
    ref /= np.sqrt(np.einsum("ij,ij->i", ref, ref))[:, None] + np.float32(1e-12)
    ref2 = np.cross(axis_dir, ref)
    return np.arctan2(np.einsum("ij,ij->i", n, ref2), np.einsum("ij,ij->i", n, ref))


_SPEAR_KEYS = ("head_start", "length", "bract_phase", "purple", "pale", "bract_pitch", "white")
_SPEAR_DEFAULTS = {"pale": 0.03, "bract_pitch": 0.05, "white": 0.0}
_STALK_KEYS = ("top_r", "top_g", "top_b", "fade", "bract_phase", "bract_pitch", "purple")


class _Laps:
    """Milliseconds spent per named step, written into `timing` (each call ends a step)."""

    def __init__(self, timing: dict):
        self.timing = timing
        self.t0 = time.perf_counter()

    def __call__(self, name: str) -> None:
        t1 = time.perf_counter()
        self.timing[name] = round((t1 - self.t0) * 1000.0, 3)
        self.t0 = t1


def render_frame(seed: int, index: int, settings: RenderSettings = RenderSettings()) -> SimFrame:
    timing: dict[str, float] = {}
    lap = _Laps(timing)

    ss = np.random.SeedSequence([int(seed), int(index)])
    rng_scene, rng_light, rng_sensor, rng_aug, rng_view = (np.random.default_rng(s) for s in ss.spawn(5))
    weather = settings.weather_of(index)
    intr = d435i_color_intrinsics(settings.resolution)
    H = intr.height
    view = "low" if rng_view.random() < settings.low_view_fraction else "steep"
    half_fov_v = float(np.arctan(min(intr.ppy, H - intr.ppy) / intr.fy))
    scene = scn.generate_scene(rng_scene, settings.cut_height_m, view, rng_view, weather,
                               settings.greenhouse_prob, half_fov_v, thin_share=settings.thin_spear_share)
    lap("scene")
    return render_view(scene, scene.pose, view, intr, weather, rng_light, rng_sensor, rng_aug, settings, seed, index,
                       timing)


def render_view(scene: scn.Scene, pose: CameraPose, view: str, intr: Intrinsics, weather: str,
                rng_light: np.random.Generator, rng_sensor: np.random.Generator, rng_aug: np.random.Generator,
                settings: RenderSettings, seed: int, index: int, timing: dict | None = None) -> SimFrame:
    """One frame of `scene` seen from `pose` (a sequence renders one scene from many poses)."""
    timing = {} if timing is None else timing
    lap = _Laps(timing)

    W, H = intr.width, intr.height
    env = scene.environment

    # -- geometry: soil by Newton on the heightfield, capsules exactly, the greenhouse film
    # analytically ----------------------------------------------------------------------------
    rays_c = pixel_rays(intr)
    rays_w = (rays_c.reshape(-1, 3) @ pose.rotation.T.astype(np.float32)).reshape(H, W, 3)
    if view == "low":
        t_env, env_surf = env.exit(pose.position, rays_w)
        t_soil, soil_normal_half = scene.terrain.intersect_grazing(pose.position, rays_w,
                                                                   np.minimum(t_env, np.float32(T_FAR)))
        dz = rays_w[..., 2]
        with np.errstate(divide="ignore"):
            t_plane = np.where(dz < -1e-4, (np.float32(Z_FAR) - np.float32(pose.position[2])) / dz, np.inf)
        far = ~np.isfinite(t_soil) & (t_plane >= np.float32(T_FAR)) & (t_plane < t_env)
        t_soil = np.where(far, t_plane, t_soil).astype(np.float32)
        far_half = far[::2, ::2]
        soil_normal_half[far_half] = np.array([0.0, 0.0, 1.0], np.float32)
    else:
        t_soil, soil_normal_half = scene.terrain.intersect(pose.position, rays_w)
        # The envelope is convex and holds the camera: only rays that miss the soil, or meet it
        # outside the greenhouse, can meet the film first.
        t_env = np.full((H, W), np.inf, np.float32)
        env_surf = np.zeros((H, W), np.uint8)
        if env.greenhouse:
            P = rays_w * np.where(np.isfinite(t_soil), t_soil, 0.0)[..., None] + pose.position.astype(np.float32)
            need = ~np.isfinite(t_soil) | (np.abs(P[..., 1] - np.float32(env.yc)) > np.float32(env.half_width)) | \
                (P[..., 0] < np.float32(env.x_lo)) | (P[..., 0] > np.float32(env.x_hi))
            if need.any():
                t_env[need], env_surf[need] = env.exit(pose.position, rays_w[need])
    soil_hit = t_soil < t_env
    t_bg = np.where(soil_hit, t_soil, t_env).astype(np.float32)
    lap("soil")
    caps_c = _camera_frame_caps(scene, pose)
    pieces, parent, w0, ws = split_long(caps_c, MAX_PIECE_M)
    cast = cast_perspective(pieces, intr.fx, intr.fy, intr.ppx, intr.ppy, W, H)
    lap("capsules")

    t_caps = cast.t.reshape(H, W)
    front = t_caps < t_bg
    z_true = np.where(front, t_caps, t_bg).astype(np.float32)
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
    negative_of = np.array([o.negative for o in scene.objects] + [-1])
    neg_labels = (negative_of[obj] + 1).astype(np.uint16).reshape(H, W)
    env_pix = ~flat_front & ~soil_hit.reshape(-1)  # only sky or film behind

    # -- shading: soil light at half resolution (it varies slowly; the albedo carries the detail),
    # capsules at full resolution ------------------------------------------------------------
    light = make_lighting(weather, rng_light)
    if view == "low" and rng_light.random() < 0.5:
        light = _backlight(light, pose, rng_light)
    light = env.filter_light(light)
    R32 = pose.rotation.astype(np.float32)
    cam = pose.position.astype(np.float32)
    z_img = np.where(np.isfinite(z_true), z_true, 0.0).astype(np.float32)
    P_w_img = rays_w * z_img[..., None] + cam
    footprint = None
    if view == "low":
        # Metres of soil one pixel covers: distance over focal length, stretched where the ray grazes.
        ray_len = np.sqrt(np.einsum("ijk,ijk->ij", rays_w, rays_w))
        graze = np.maximum(np.abs(rays_w[..., 2]) / ray_len, np.float32(0.06))
        footprint = z_img * ray_len / np.float32(intr.fx) / graze
    albedo = scene.terrain.albedo_at(P_w_img[..., 0], P_w_img[..., 1], footprint)
    shadow_mask = np.array([o.shadow for o in scene.objects] + [False])[caps_obj] if len(caps_obj) else None
    shadows = ShadowMap(scene, light.sun_dir_w, casters=shadow_mask)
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
        s_arc = (scene.capsules.s0[cs] + cw * scene.capsules.length[cs]).astype(np.float32)
        if is_spear.any():
            theta = _axis_angle(n[is_spear], D[is_spear], R32)
            params = np.array([[o.params.get(key, _SPEAR_DEFAULTS.get(key, 0.0)) for key in _SPEAR_KEYS]
                               for o in scene.objects], np.float32)[objs[is_spear]]
            alb[is_spear] = spear_albedo(alb[is_spear], s_arc[is_spear], theta, *params.T)
        is_stalk = kinds[objs] == scn.FERN
        if is_stalk.any():
            theta = _axis_angle(n[is_stalk], D[is_stalk], R32)
            params = np.array([[o.params.get(key, 0.0) for key in _STALK_KEYS] for o in scene.objects],
                              np.float32)[objs[is_stalk]]
            top = params[:, :3]
            fade, phase, pitch, purple = params[:, 3], params[:, 4], np.maximum(params[:, 5], 0.02), params[:, 6]
            alb[is_stalk] = stalk_albedo(alb[is_stalk], s_arc[is_stalk], theta, top, np.maximum(fade, 0.05),
                                         phase, pitch, purple)
        other = ~is_spear & ~is_stalk
        if other.any():  # a little variation along each object so distractors are not flat paint
            phase = (objs[other] % 7).astype(np.float32)
            alb[other] *= (1.0 + 0.06 * np.sin(s_arc[other] * np.float32(60.0) + phase) *
                           np.sin(s_arc[other] * np.float32(230.0) + np.float32(2.3) * phase))[:, None]
        n_w = n @ R32.T
        P_w = P_w_img.reshape(-1, 3)[ci]
        rad[ci] = shade(alb, n_w, gloss, _soften(shadows.lit(P_w, n_w), light), light, P_w, cam)
    lap("shadows")
    sky = env_pix & ~np.isfinite(t_env.reshape(-1))
    if env_pix.any():
        e = np.flatnonzero(env_pix)
        rad[e] = env.radiance(rays_w.reshape(-1, 3)[e], t_env.reshape(-1)[e], env_surf.reshape(-1)[e], cam, light)
        # Auto-exposure meters part of the bright sky: the more it does, the darker the foreground.
        lum = rad @ np.array([0.2126, 0.7152, 0.0722], np.float32)
        fg = float(np.mean(np.minimum(lum[~env_pix], 4.0))) if (~env_pix).any() else 0.2
        whole = float(np.mean(np.minimum(lum, 4.0)))
        weight = float(rng_light.uniform(0.0, 1.0))
        factor = float(np.clip(fg / max(weight * fg + (1 - weight) * whole, 1e-6), 0.3, 1.0))
        light = replace(light, exposure=light.exposure * factor)
    color, saturated = sensor(rad.reshape(H, W, 3), light, rng_sensor)
    lap("shading")

    z_inf = z_true
    film = (env_pix & np.isfinite(t_env.reshape(-1))).reshape(H, W)
    depth = apply_d435i(z_inf, radius.reshape(H, W), obj.reshape(H, W).astype(np.int32), saturated, weather == "sunny",
                        intr.fx, settings.depth, rng_sensor, intr.depth_scale,
                        textureless=film if film.any() else None)
    lap("depth")
    applied = []
    if settings.augment:
        color, applied = augment(color, z_inf, list(settings.augment), settings.augment_prob, rng_aug)
    lap("augment")
    truth = _truth(scene, pose, intr, labels, cast, parent, w0, ws, weather, seed, index, light, applied,
                   settings)
    truth["view"] = view
    truth["environment"] = env.summary()
    truth["soil"] = scene.terrain.soil
    truth["sky_pixels"] = int(sky.sum())
    truth["film_pixels"] = int(film.sum())
    truth["negatives"] = _negatives_truth(scene, pose, intr, neg_labels, kinds, obj)
    lap("truth")
    return SimFrame(index=index, seed=seed, weather=weather, intrinsics=intr, pose=pose, color=color, depth=depth,
                    depth_true=z_inf, labels=labels, truth=truth, timing_ms=timing, negatives=neg_labels,
                    view=view)


def _label_boxes(labels: np.ndarray, n: int, mask: np.ndarray | None = None):
    """Boxes [x0, y0, x1, y1] (exclusive ends; None if empty) and pixel counts of labels 1..n."""
    lab = labels.reshape(-1).astype(np.int64)
    sel = np.flatnonzero(lab if mask is None else lab * mask.reshape(-1))
    k = lab[sel] - 1
    W = labels.shape[1]
    u, v = sel % W, sel // W
    counts = np.bincount(k, minlength=n)
    lo_u = np.full(n, 1 << 30)
    lo_v = np.full(n, 1 << 30)
    hi_u = np.full(n, -1)
    hi_v = np.full(n, -1)
    np.minimum.at(lo_u, k, u)
    np.minimum.at(lo_v, k, v)
    np.maximum.at(hi_u, k, u)
    np.maximum.at(hi_v, k, v)
    boxes = [None if counts[i] == 0 else [float(lo_u[i]), float(lo_v[i]), float(hi_u[i] + 1), float(hi_v[i] + 1)]
             for i in range(n)]
    return boxes, counts


def _negatives_truth(scene, pose, intr, neg_labels, kinds, obj) -> list[dict]:
    n = len(scene.negatives)
    if n == 0:
        return []
    boxes, counts = _label_boxes(neg_labels, n)
    stem_obj = np.append(kinds == scn.FERN, False)
    stem_boxes, stem_counts = _label_boxes(neg_labels, n, stem_obj[obj].reshape(neg_labels.shape))
    out = []
    for k, ng in enumerate(scene.negatives):
        base_c = pose.to_camera(ng.base[None])[0]
        uv = project(base_c[None], intr)[0]
        out.append({"id": k + 1, "kind": ng.kind, "visible_box": boxes[k], "visible_pixels": int(counts[k]),
                    "stem_visible_box": stem_boxes[k], "stem_visible_pixels": int(stem_counts[k]),
                    "base_m": _r(base_c), "top_m": _r(pose.to_camera(ng.top[None])[0]),
                    "height_m": round(ng.height, 6), "base_radius_m": round(ng.base_radius, 6),
                    "age": round(ng.age, 3),
                    "base_visible": bool(base_c[2] > 0 and _seen_near(neg_labels, uv, k + 1))})
    return out


def _soften(lit: np.ndarray, light) -> np.ndarray:
    # Overcast: what little direct light there is still leaves faint shadows.
    return lit if light.hard_shadows else np.float32(0.5) + np.float32(0.5) * lit


class ShadowMap:
    """Orthographic depth map of the capsules seen from the sun (soil casts no shadows). A point is
    lit when nothing in the map is nearer the sun than the point itself, less a small bias."""

    TEXEL = 0.003  # 3 mm: sharp enough for sun shadows at 0.3-0.8 m, and cheap
    FAR = 2.5  # the map plane sits this far towards the sun from the scene centre

    def __init__(self, scene: scn.Scene, sun_w: np.ndarray, half_extent: float = 0.7,
                 casters: np.ndarray | None = None):
        L = sun_w / np.linalg.norm(sun_w)
        e1 = np.cross(L, [0.0, 0.0, 1.0])
        e1 = e1 / np.linalg.norm(e1) if np.linalg.norm(e1) > 1e-6 else np.array([1.0, 0.0, 0.0])
        e2 = np.cross(L, e1)
        self.L = L
        self.centre = np.array([*scene.cluster_centres[:, :2].mean(axis=0), 0.0])
        self.basis = np.stack([e1, e2, L], axis=1).astype(np.float32)  # columns
        caps = scene.capsules
        if casters is not None:
            caps = Capsules(caps.a[casters], caps.b[casters], caps.r[casters], caps.obj[casters],
                            caps.s0[casters], caps.length[casters])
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

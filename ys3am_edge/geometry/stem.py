"""One spear from its mask and depth: axis, key points, adaptive sections, base on the soil, cut point.

Our method (`model_stem`), each step chosen by measurement on the simulator
(`ys3am-edge eval geometry`, docs/geometry-accuracy.md):

1. Depth completion inside the mask (completion.py).
2. The mask is cut into 3 px bins along its 2D principal axis (all mask pixels; depth only where
   the completion reached). Per bin: the mid-point of the mask's extent across the axis (a
   centreline that follows a curved spear), the mask width from its area (pixel count / bin
   length: unbiased whatever the spear's angle in the image), and the median completed depth of
   the central band. Deprojected, these are points on the spear's front ridge line.
3. A robust 3D line (principal axis; points over 3 MAD and 12 mm off dropped) gives the axis
   direction. Each ridge point is pushed back along its pixel ray by r / sin(ray, axis) onto the
   axis, r being the bin's radius from the mask width at its depth. (A circle fitted to the
   visible arc, three-point or least-squares, is dominated by depth noise at these radii: ~1 mm
   noise on a 4-10 mm radius; the silhouette width is far steadier. The paper's three-point
   circles measure 137 % mean width error on the benchmark.)
4. Top key point: the mask's far end. Seen from the side, its pixel's ray met with the axis; seen
   along the stem (ray within 35 degrees of the axis, where that is ill-conditioned), the last
   bin with depth plus the remaining mask length at the local metres per pixel.
5. Bottom key point: where the line through the lowest third of the axis meets the soil plane,
   its offset refined on soil within 5 cm (median), so a base hidden by weeds or a clod is still
   found. When the visible spear reaches the soil (`base_seen`), the ray through the mask's
   bottom-end centreline meets the soil at the stem's front and the base is one radius behind:
   laterally better than extending a line through noisy depth.
6. N equal sections between bottom and top (N = 4, 5, ... 10 until MAX(RMSE_i) < epsilon,
   paper §2.6.4): each a local line through its axis points (batched covariance eigen-solve),
   RMSE_i the RMS offset of its axis points from its line; its radius from a line r(s) through its
   unoccluded bins, or from the stem's robust taper where it has no width or an occluder narrowed
   it (occluders only ever narrow the silhouette).
7. Cut point: on the section polyline at `cut_height_m` above the soil (below it if negative).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ys3am_edge.geometry.completion import CompletionParams, complete_depth
from ys3am_edge.geometry.deproject import deproject, normalized_rays
from ys3am_edge.types import Intrinsics, Section, StemModel


@dataclass(frozen=True)
class GeometryParams:
    cut_height_m: float = 0.02
    epsilon_m: float = 0.005  # paper: MAX(RMSE_i) < 5 mm
    min_sections: int = 4
    max_sections: int = 10
    bin_px: float = 3.0
    min_mask_pixels: int = 40
    min_depth_pixels: int = 15
    min_length_m: float = 0.02
    base_gap_m: float = 0.015  # the visible spear reaches within this of the soil: base seen
    max_base_gap_m: float = 0.10  # a base further than this below the visible part is not guessed
    local_soil_radius_m: float = 0.05
    completion: CompletionParams = field(default_factory=CompletionParams)


def params_from_config(cfg) -> GeometryParams:
    """GeometryParams from a validated Config (its [geometry] and [harvest] tables)."""
    g = cfg.geometry
    return GeometryParams(cut_height_m=cfg.harvest.cut_height_m, epsilon_m=g.epsilon_m,
                          min_sections=min(g.min_sections, g.max_sections), max_sections=g.max_sections,
                          min_depth_pixels=g.min_depth_pixels,
                          completion=CompletionParams(max_distance_m=g.max_distance_m,
                                                      max_iterations=g.completion_iterations))


def rejected(stem_id: int, reason: str) -> StemModel:
    return StemModel(stem_id=stem_id, status=reason)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (N,3) with (3,) (np.cross has a large fixed cost)."""
    return np.stack([a[:, 1] * b[2] - a[:, 2] * b[1], a[:, 2] * b[0] - a[:, 0] * b[2],
                     a[:, 0] * b[1] - a[:, 1] * b[0]], axis=1)


def _linefit(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Least-squares slope and intercept of y = a x + b (np.polyfit costs ~50 us a call)."""
    xm, ym = float(x.mean()), float(y.mean())
    dx = x - xm
    sxx = float(dx @ dx)
    a = float(dx @ (y - ym)) / sxx if sxx > 0 else 0.0
    return a, ym - a * xm


def _median(x: np.ndarray) -> float:
    """np.median without its fixed overhead (it dominates on the ~100 values used here)."""
    n = len(x)
    part = np.partition(x, [(n - 1) // 2, n // 2])
    return 0.5 * float(part[(n - 1) // 2] + part[n // 2])


def _robust_line(p: np.ndarray, floor_m: float = 0.012) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre, unit direction and inlier mask of a 3D line through points (principal axis; points
    further than 3 MAD, and at least `floor_m`, from it are dropped: the floor keeps the ends of a
    bent spear, whose sagitta reaches ~1 cm, while an occluder's depth is several cm off)."""
    keep = np.ones(len(p), bool)
    for _ in range(2):
        c = p[keep].mean(axis=0)
        q = p[keep] - c
        _, vecs = np.linalg.eigh(q.T @ q)
        d = vecs[:, -1]
        r = np.linalg.norm(_cross(p - c, d), axis=1)
        med = _median(r[keep])
        mad = _median(np.abs(r[keep] - med)) + 1e-9
        new = r < max(med + 3 * 1.4826 * mad, floor_m)
        if new.sum() < 3 or np.array_equal(new, keep):
            break
        keep = new
    return c, d, keep


def _grouped_median(values: np.ndarray, groups: np.ndarray, n: int) -> np.ndarray:
    """Median of `values` per group 0..n-1 (nan for empty groups), vectorized."""
    out = np.full(n, np.nan)
    if len(values) == 0:
        return out
    order = np.lexsort((values, groups))
    g = groups[order]
    counts = np.bincount(g, minlength=n)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    has = counts > 0
    lo = starts[has] + (counts[has] - 1) // 2
    hi = starts[has] + counts[has] // 2
    out[has] = 0.5 * (values[order][lo] + values[order][hi])
    return out


def _grouped_quantile(values: np.ndarray, groups: np.ndarray, n: int, q: float) -> np.ndarray:
    """The q-quantile (nearest rank) of `values` per group 0..n-1 (nan for empty groups)."""
    out = np.full(n, np.nan)
    if len(values) == 0:
        return out
    order = np.lexsort((values, groups))
    counts = np.bincount(groups, minlength=n)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    has = counts > 0
    pick = starts[has] + np.minimum((q * (counts[has] - 1) + 0.5).astype(np.int64), counts[has] - 1)
    out[has] = values[order][pick]
    return out


def _sections(A: np.ndarray, s: np.ndarray, r: np.ndarray, s_bot: float, s_top: float, n: int,
              centre: np.ndarray, d: np.ndarray):
    """N sections between s_bot and s_top of axis points A (param s along d from centre).
    Returns centres (n,3), directions (n,3), radii (n,), rmse (n,) with nan where a section has
    fewer than 3 points (centre and direction then from the global line)."""
    edges = np.linspace(s_bot, s_top, n + 1)
    k = np.clip(np.searchsorted(edges, s, side="right") - 1, 0, n - 1)
    inside = (s >= s_bot) & (s <= s_top)
    k, Ak, rk = k[inside], A[inside], r[inside]
    cnt = np.bincount(k, minlength=n).astype(float)
    mids = 0.5 * (edges[:-1] + edges[1:])
    centres = centre + mids[:, None] * d
    dirs = np.tile(d, (n, 1))
    rmse = np.full(n, np.nan)
    full = cnt >= 3
    if full.any():
        mean = np.stack([np.bincount(k, Ak[:, j], n) for j in range(3)], axis=1) / np.maximum(cnt, 1)[:, None]
        dev = Ak - mean[k]
        cov = np.einsum("ni,nj->nij", dev, dev)
        C = np.zeros((n, 3, 3))
        np.add.at(C, k, cov)
        _, vecs = np.linalg.eigh(C[full])
        loc = vecs[:, :, -1]
        loc *= np.sign(loc @ d)[:, None]
        # Keep the local direction only where the section's points span enough of it.
        dirs[full] = loc
        # The section centre: its local line at the section's mid parameter.
        t_mid = ((centres[full] - mean[full]) * loc).sum(axis=1)
        centres[full] = mean[full] + t_mid[:, None] * loc
        off = dev - (dev * dirs[k]).sum(axis=1, keepdims=True) * dirs[k]
        sq = np.bincount(k, (off ** 2).sum(axis=1), n)
        rmse[full] = np.sqrt(sq[full] / cnt[full])
    # Radius at each section's middle from a straight line r(s) through its bins (the stem tapers,
    # fast in the head), after dropping bins an occluder narrowed (under 85 % of the section's
    # 70th percentile); sections with under 3 such bins keep the percentile itself.
    wk = np.isfinite(rk)  # bins near the mask ends carry no width
    upper = _grouped_quantile(rk[wk], k[wk], n, 0.7)
    use = wk & (rk >= 0.85 * np.nan_to_num(upper[k], nan=np.inf))
    kk, ss, rr = k[use], s[inside][use], rk[use]
    c = np.bincount(kk, minlength=n).astype(float)
    S1, S2 = np.bincount(kk, ss, n), np.bincount(kk, ss * ss, n)
    R1, SR = np.bincount(kk, rr, n), np.bincount(kk, ss * rr, n)
    den = c * S2 - S1 * S1
    fit = (c >= 3) & (np.abs(den) > 1e-18)
    slope = np.where(fit, (c * SR - S1 * R1) / np.where(fit, den, 1.0), 0.0)
    icpt = np.where(c > 0, (R1 - slope * S1) / np.maximum(c, 1), 0.0)
    radii = np.where(fit, icpt + slope * mids, upper)
    return centres, dirs, radii, rmse, edges


def _walk_to_height(poly: np.ndarray, plane: np.ndarray, height: float) -> tuple[np.ndarray, int]:
    """Point on a bottom-to-top polyline at `height` above the plane, and the segment it is on.
    Below the first vertex (negative heights) the first segment is extended."""
    h = poly @ plane[:3] + plane[3]
    h = h - h[0]
    k = int(np.searchsorted(h, height))
    k = min(max(k, 1), len(poly) - 1)
    dh = h[k] - h[k - 1]
    f = (height - h[k - 1]) / dh if abs(dh) > 1e-9 else 0.0
    return poly[k - 1] + f * (poly[k] - poly[k - 1]), k - 1


def stem_roi(us: np.ndarray, vs: np.ndarray, shape: tuple[int, int]) -> tuple[tuple[int, int, int, int], np.ndarray]:
    """The region a spear's depth is completed in: its pixels' bounding box grown by 6 px, clipped
    to the image, as (x0, x1, y0, y1) and the spear's mask inside it."""
    H, W = shape
    x0, x1 = max(int(us.min()) - 6, 0), min(int(us.max()) + 7, W)
    y0, y1 = max(int(vs.min()) - 6, 0), min(int(vs.max()) + 7, H)
    roi_mask = np.zeros((y1 - y0, x1 - x0), bool)
    roi_mask[vs - y0, us - x0] = True
    return (x0, x1, y0, y1), roi_mask


def model_stem(stem_id: int, mask: np.ndarray, depth_m: np.ndarray, intr: Intrinsics, plane: np.ndarray | None,
               params: GeometryParams = GeometryParams(), soil_points: np.ndarray | None = None,
               n_sections: int | None = None) -> StemModel:
    """Model one spear. `mask` bool HxW, `depth_m` float32 HxW metres (0 invalid); `plane` the soil
    plane [a, b, c, d] (unit normal up) or None; `soil_points` (N,3) for the local soil height;
    `n_sections` fixes N instead of choosing it adaptively."""
    vs, us = np.nonzero(mask)
    return model_stem_pixels(stem_id, us, vs, depth_m, intr, plane, params, soil_points, n_sections)


def model_stem_pixels(stem_id: int, us: np.ndarray, vs: np.ndarray, depth_m: np.ndarray, intr: Intrinsics,
                      plane: np.ndarray | None, params: GeometryParams = GeometryParams(),
                      soil_points: np.ndarray | None = None, n_sections: int | None = None) -> StemModel:
    """`model_stem` for a spear given as its pixel coordinates (columns us, rows vs)."""
    H, W = depth_m.shape
    if len(us) == 0:
        return rejected(stem_id, "empty_mask")
    if len(us) < params.min_mask_pixels:
        return rejected(stem_id, "mask_too_small")
    if us.min() == 0 or vs.min() == 0 or us.max() == W - 1 or vs.max() == H - 1:
        return rejected(stem_id, "touches_border")
    if plane is None or not np.all(np.isfinite(plane)):
        return rejected(stem_id, "no_soil_plane")
    (x0, x1, y0, y1), roi_mask = stem_roi(us, vs, (H, W))
    filled, n_seed = complete_depth(depth_m[y0:y1, x0:x1], roi_mask, params.completion)
    if n_seed < params.min_depth_pixels:
        return rejected(stem_id, "too_few_depth")
    # The 2D analysis (bins, widths, the mask's far end) uses every mask pixel; depth only where
    # the completion reached (a spear in another object's stereo shadow can lack it for most of
    # its length, and its mask still says where it goes).
    z = filled[vs - y0, us - x0].astype(np.float64)
    u, v = us.astype(np.float64), vs.astype(np.float64)
    if int((z > 0).sum()) < params.min_depth_pixels:
        return rejected(stem_id, "too_few_depth")

    # 2D principal axis and bins along it.
    c2 = np.array([u.mean(), v.mean()])
    q = np.stack([u, v], axis=1) - c2
    evals, evecs = np.linalg.eigh(q.T @ q)
    e, n2 = evecs[:, 1], evecs[:, 0]
    s_px, t_px = q @ e, q @ n2
    b = np.floor((s_px - s_px.min()) / params.bin_px).astype(np.int64)
    nb = int(b.max()) + 1
    if nb < 4:
        return rejected(stem_id, "too_short")
    cnt = np.bincount(b, minlength=nb)
    tmin = np.full(nb, np.inf)
    tmax = np.full(nb, -np.inf)
    np.minimum.at(tmin, b, t_px)
    np.maximum.at(tmax, b, t_px)
    tc = np.where(cnt > 0, 0.5 * (np.where(cnt > 0, tmin, 0) + np.where(cnt > 0, tmax, 0)), 0.0)
    width_px = cnt / params.bin_px
    central = (np.abs(t_px - tc[b]) <= np.maximum(1.0, 0.25 * width_px[b])) & (z > 0)
    zb = _grouped_median(z[central], b[central], nb)
    good = np.isfinite(zb) & (cnt > 0)
    good[[0, nb - 1]] = False  # end bins are partial
    if good.sum() < 3:
        return rejected(stem_id, "too_few_depth")
    idx = np.nonzero(good)[0]
    s_c = s_px.min() + (idx + 0.5) * params.bin_px
    uc = c2[0] + s_c * e[0] + tc[idx] * n2[0]
    vc = c2[1] + s_c * e[1] + tc[idx] * n2[1]
    P = deproject(uc, vc, zb[idx], intr)
    # Metres per pixel across the axis at unit depth.
    mpp = np.hypot(n2[0] / intr.fx, n2[1] / intr.fy)
    r = 0.5 * width_px[idx] * zb[idx] * mpp
    r = 0.5 * width_px[idx] * (zb[idx] + r) * mpp  # the silhouette is at the axis' depth
    # The ridge line only sets the viewing angle of the push below; one unweighted fit suffices
    # (the robust fit follows, on the axis points).
    q3 = P - P.mean(axis=0)
    d = np.linalg.eigh(q3.T @ q3)[1][:, -1]
    n_up = plane[:3]
    if d @ n_up < 0:
        d = -d
    if abs(d @ n_up) < 0.17:  # within 10 degrees of lying on the soil
        return rejected(stem_id, "axis_parallel_to_soil")
    rays = P / np.linalg.norm(P, axis=1, keepdims=True)
    sin_a = np.linalg.norm(_cross(rays, d), axis=1)
    A = P + rays * (r / np.maximum(sin_a, 0.3))[:, None]
    centre, d, keep = _robust_line(A)
    if d @ n_up < 0:
        d = -d
    A, r = A[keep], r[keep]
    s_ax = (A - centre) @ d

    # Top: beyond the last bin with depth, the mask goes on to the apex; that extra length in
    # pixels is converted with the local metres-per-pixel along the axis (from the 3D spacing of
    # the top bins). Meeting the apex pixel's ray with the axis would be ill-conditioned when the
    # camera looks down along the spear.
    s2 = s_c[keep]
    top_sign = 1.0 if np.dot(s2 - s2.mean(), s_ax - s_ax.mean()) >= 0 else -1.0
    order = np.argsort(s2 * top_sign)
    upper = order[-max(3, len(order) // 3):]
    ds2 = np.abs(np.diff(s2[upper][np.argsort(s2[upper])]))
    dax = np.abs(np.diff(s_ax[upper][np.argsort(s2[upper])]))
    m_per_px = float(np.sum(dax) / max(np.sum(ds2), 1e-9))
    i_far = int(np.argmax(s_px * top_sign))
    extra_px = max(float(s_px[i_far] * top_sign) - float(np.max(s2 * top_sign)), 0.0)
    s_top = float(s_ax[order[-1]]) + extra_px * m_per_px
    # Where the camera sees the spear from the side, meeting the far-end pixel's ray with the axis
    # is exact for a straight spear and does not assume a constant scale over a long extension.
    ray = np.array([*normalized_rays(u[i_far], v[i_far], intr), 1.0])
    ray /= np.linalg.norm(ray)
    cos_ra = float(ray @ d)
    if abs(cos_ra) < np.cos(np.radians(35.0)) and extra_px > 0:
        # Closest point on the line centre + s d to the ray t * ray.
        s_ray = (cos_ra * (ray @ centre) - d @ centre) / (1.0 - cos_ra * cos_ra)
        if s_ray > float(s_ax[order[-1]]):
            s_top = s_ray

    # Bottom: the axis meets the soil. The line through the lowest third of the visible axis is
    # extended (a bent spear's base follows its lower part, not its overall line), to the soil
    # plane with its offset taken from the soil near the spear.
    lo = s_ax <= s_ax.min() + max(0.35 * (s_ax.max() - s_ax.min()), 0.03)
    if lo.sum() >= 5:
        c_lo, d_lo, _ = _robust_line(A[lo], 0.004)
        if d_lo @ d < 0:
            d_lo = -d_lo
        if abs(d_lo @ n_up) < 0.17 or d_lo @ d < 0.9:
            c_lo, d_lo = centre, d
    else:
        c_lo, d_lo = centre, d
    plane_l = plane.copy()
    t_lo = -(n_up @ c_lo + plane[3]) / (n_up @ d_lo)
    if soil_points is not None and len(soil_points):
        guess = c_lo + t_lo * d_lo
        dd = soil_points - guess
        near = soil_points[np.einsum("ij,ij->i", dd, dd) < params.local_soil_radius_m ** 2]
        if len(near) >= 20:
            plane_l[3] = plane[3] - _median(near @ n_up + plane[3])
            t_lo = -(n_up @ c_lo + plane_l[3]) / (n_up @ d_lo)
    bottom = c_lo + t_lo * d_lo
    s_bot = float((bottom - centre) @ d)
    if s_top - s_bot < params.min_length_m:
        return rejected(stem_id, "too_short")
    lowest = float(s_ax.min())
    base_seen = (lowest - s_bot) * (n_up @ d) < params.base_gap_m
    if (lowest - s_bot) > params.max_base_gap_m:
        return rejected(stem_id, "base_too_far")  # a guess that long is not a cut point
    if base_seen:
        # The mask shows where the spear enters the soil: the ray through its bottom-end centre
        # meets the soil at the stem's front; the axis is one radius further back. Laterally this
        # is far better than extending a 3D line fitted to noisy depth.
        end = int(np.argmin(s_px * top_sign))
        s_end = float(s_px[end])
        # The centreline near the end, from the full bins next to it (the end bin itself is cut
        # obliquely by the soil line and would pull the centre sideways).
        filled_bins = np.nonzero(cnt > 0)[0]
        near_end = filled_bins[np.argsort(np.abs(filled_bins - b[end]))][1:7]
        s_bins = s_px.min() + (near_end + 0.5) * params.bin_px
        t_end = float(np.polyval(_linefit(s_bins, tc[near_end]), s_end)) if len(near_end) >= 3 \
            else float(tc[b[end]])
        ub = c2 + s_end * e + t_end * n2
        ray_b = np.array([*normalized_rays(ub[0], ub[1], intr), 1.0])
        den = float(n_up @ ray_b)
        if abs(den) > 1e-6:
            hit = ray_b * (-plane_l[3] / den)
            horiz = ray_b / np.linalg.norm(ray_b)
            horiz = horiz - (horiz @ n_up) * n_up
            r0 = _median(r[np.argsort(s_ax)[:3]])
            cand = hit + r0 * horiz / max(np.linalg.norm(horiz), 1e-9)
            if np.linalg.norm(cand - bottom) < 0.03:  # agrees with the 3D line: take it
                bottom = cand
                s_bot = float((bottom - centre) @ d)
    top = centre + s_top * d
    # The modelled apex must reproject onto the mask's far end; if not, the fit went wrong.
    uv_top = np.array([top[0] / top[2] * intr.fx + intr.ppx, top[1] / top[2] * intr.fy + intr.ppy])
    far = np.array([u[i_far], v[i_far]])
    span = float(s_px.max() - s_px.min())
    if np.linalg.norm(uv_top - far) > max(8.0, 0.1 * span):
        return rejected(stem_id, "inconsistent_top")

    best = None
    for n in ([n_sections] if n_sections else range(params.min_sections, params.max_sections + 1)):
        cen, dirs, rad, rmse, edges = _sections(A, s_ax, r, s_bot, s_top, n, centre, d)
        max_rmse = float(np.nanmax(rmse)) if np.isfinite(rmse).any() else float("nan")
        best = (n, cen, dirs, rad, rmse, edges, max_rmse)
        if not (max_rmse >= params.epsilon_m):  # nan (too few points per section) stops too
            break
    n, cen, dirs, rad, rmse, edges, max_rmse = best
    # Sections with no visible bins (hidden base) take the radius of the nearest one that has.
    have = np.isfinite(rad)
    if not have.any():
        return rejected(stem_id, "no_width")
    idx_have = np.nonzero(have)[0]
    # The stem's taper: a line r(s) through all its bins below the head, refitted twice without
    # the bins more than 10 % under it (occluders only ever narrow a bin). A section with no width
    # of its own (a hidden base) or one narrower than 80 % of the taper (an occluder over most of
    # it) takes the taper's value at its middle.
    mids_s = 0.5 * (edges[:-1] + edges[1:])
    body = s_ax < s_bot + 0.85 * (s_top - s_bot)
    taper = None
    if body.sum() >= 4:
        sel = body.copy()
        for _ in range(3):
            slope, icpt = _linefit(s_ax[sel], r[sel])
            line = icpt + slope * s_ax
            sel = body & (r >= 0.9 * line)
            if sel.sum() < 4:
                break
        taper = np.clip(icpt + slope * mids_s, 0.5 * np.nanmin(rad), 1.5 * np.nanmax(rad))
    if taper is not None:
        rad = np.where(~have | (rad < 0.8 * taper), taper, rad)
    else:
        rad = rad[idx_have[np.abs(np.arange(n)[:, None] - idx_have[None]).argmin(axis=1)]]
    poly = np.vstack([bottom, cen, top])
    seg_len = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    length = float(seg_len.sum())
    sec_len = np.full(n, length / n)
    sections = tuple(Section(center_m=tuple(map(float, cen[i])), radius_m=float(rad[i]), length_m=float(sec_len[i]),
                             axis=tuple(map(float, dirs[i])), rmse_m=float(rmse[i]) if np.isfinite(rmse[i]) else 0.0)
                     for i in range(n))
    cut, seg_k = _walk_to_height(poly, plane_l, params.cut_height_m)
    sec_k = min(max(seg_k - 1, 0), n - 1)
    axis_dir = dirs[sec_k]
    view = cut / np.linalg.norm(cut)
    approach = view - (view @ axis_dir) * axis_dir
    approach /= np.linalg.norm(approach)
    gap = max(lowest - s_bot, 0.0)
    fit_rms = float(np.nanmean(rmse)) if np.isfinite(rmse).any() else 0.0
    uncertainty = float(np.sqrt(fit_rms ** 2 + (0.03 * gap) ** 2 + 0.001 ** 2))
    return StemModel(stem_id=stem_id, status="ok", top_m=tuple(map(float, top)), bottom_m=tuple(map(float, bottom)),
                     base_seen=bool(base_seen), sections=sections, max_rmse_m=max_rmse, length_m=length,
                     cut_point_m=tuple(map(float, cut)), approach=tuple(map(float, approach)),
                     cut_radius_m=float(rad[sec_k]), cut_uncertainty_m=uncertainty, base_gap_m=float(gap))

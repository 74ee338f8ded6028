"""The paper's section model as written (§2.6), for side-by-side measurement with ours.

- 3D points of the mask contour (completed depth), a least-squares line x = k1 z + b1,
  y = k2 z + b2 (eq. 5-8, with n where the text prints 2);
- top and bottom key points: the mask's highest and lowest pixels, deprojected and put on the line;
  length = their distance (eq. 9), N equal sections between them;
- each section's centre and radius from the three-point circle (eq. 10-13) through the left end,
  middle and right end of the mask row through the section's middle (horizontal cuts, the stem
  assumed parallel to the camera y axis);
- RMSE_i (eq. 16): cross-section centres of the rows in section i against the line;
- adaptive N: from 4, one more until MAX(RMSE_i) < epsilon or N = 10 (Table 5);
- no soil plane: the cut point is `cut_height_m` above the bottom key point along the line.
"""

from __future__ import annotations

import cv2
import numpy as np

from ys3am_edge.geometry.completion import complete_depth
from ys3am_edge.geometry.deproject import deproject
from ys3am_edge.geometry.stem import GeometryParams, rejected
from ys3am_edge.types import Intrinsics, Section, StemModel


def _three_point_circle(p1, p2, p3):
    """Centre (x, z) and radius through three (x, z) points (eq. 10-13); arrays over rows."""
    a = p1[:, 0] - p2[:, 0]
    b = p1[:, 1] - p2[:, 1]
    c = p1[:, 0] - p3[:, 0]
    d = p1[:, 1] - p3[:, 1]
    e = (p1[:, 0] ** 2 - p2[:, 0] ** 2 + p1[:, 1] ** 2 - p2[:, 1] ** 2) / 2
    f = (p1[:, 0] ** 2 - p3[:, 0] ** 2 + p1[:, 1] ** 2 - p3[:, 1] ** 2) / 2
    den = b * c - a * d
    with np.errstate(divide="ignore", invalid="ignore"):
        z0 = (c * e - a * f) / den
        x0 = (e * d - b * f) / (a * d - b * c)
    r = np.hypot(x0 - p1[:, 0], z0 - p1[:, 1])
    return x0, z0, r


def model_stem_paper(stem_id: int, mask: np.ndarray, depth_m: np.ndarray, intr: Intrinsics,
                     params: GeometryParams = GeometryParams(), n_sections: int | None = None) -> StemModel:
    H, W = mask.shape
    vs, us = np.nonzero(mask)
    if len(us) < params.min_mask_pixels:
        return rejected(stem_id, "mask_too_small" if len(us) else "empty_mask")
    if us.min() == 0 or vs.min() == 0 or us.max() == W - 1 or vs.max() == H - 1:
        return rejected(stem_id, "touches_border")
    x0, x1 = max(int(us.min()) - 6, 0), min(int(us.max()) + 7, W)
    y0, y1 = max(int(vs.min()) - 6, 0), min(int(vs.max()) + 7, H)
    filled_roi, n_seed = complete_depth(depth_m[y0:y1, x0:x1], mask[y0:y1, x0:x1], params.completion)
    if n_seed < params.min_depth_pixels:
        return rejected(stem_id, "too_few_depth")
    filled = np.zeros(mask.shape, np.float32)
    filled[y0:y1, x0:x1] = filled_roi
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cpx = np.vstack([c.reshape(-1, 2) for c in contours])
    zc = filled[cpx[:, 1], cpx[:, 0]]
    ok = zc > 0
    if ok.sum() < 10:
        return rejected(stem_id, "too_few_depth")
    P = deproject(cpx[ok, 0], cpx[ok, 1], zc[ok], intr)
    x, y, z = P[:, 0], P[:, 1], P[:, 2]
    n = len(z)
    den = n * np.sum(z * z) - np.sum(z) ** 2
    if abs(den) < 1e-12:
        return rejected(stem_id, "degenerate_line")
    k1 = (n * np.sum(x * z) - np.sum(x) * np.sum(z)) / den
    b1 = (np.sum(x) - k1 * np.sum(z)) / n
    k2 = (n * np.sum(y * z) - np.sum(y) * np.sum(z)) / den
    b2 = (np.sum(y) - k2 * np.sum(z)) / n
    d = np.array([k1, k2, 1.0])
    d /= np.linalg.norm(d)
    p0 = np.array([b1, b2, 0.0])

    def on_line(p):
        return p0 + ((p - p0) @ d) * d

    fz = filled[vs, us]
    good = fz > 0
    vg, ug, zg = vs[good], us[good], fz[good]
    top = on_line(deproject(ug[np.argmin(vg)], vg[np.argmin(vg)], zg[np.argmin(vg)], intr))
    bottom = on_line(deproject(ug[np.argmax(vg)], vg[np.argmax(vg)], zg[np.argmax(vg)], intr))
    if (top - bottom) @ d < 0:
        d = -d
    length = float(np.linalg.norm(top - bottom))
    if length < params.min_length_m:
        return rejected(stem_id, "too_short")

    # Cross-section centres of every mask row (three-point circles on the row's arc).
    rows = np.unique(vg)
    lo = np.full(H, W, np.int64)
    hi = np.full(H, -1, np.int64)
    np.minimum.at(lo, vg, ug)
    np.maximum.at(hi, vg, ug)
    rr = rows[(hi[rows] - lo[rows]) >= 2]
    mid = (lo[rr] + hi[rr]) // 2
    pts = []
    for col in (lo[rr], mid, hi[rr]):
        zz = filled[rr, col]
        pts.append(deproject(col, rr, zz, intr))
    valid = (filled[rr, lo[rr]] > 0) & (filled[rr, mid] > 0) & (filled[rr, hi[rr]] > 0)
    rr = rr[valid]
    p1, p2, p3 = (p[valid][:, [0, 2]] for p in pts)
    cx, cz, crad = _three_point_circle(p1, p2, p3)
    cy = pts[1][valid][:, 1]
    centres = np.stack([cx, cy, cz], axis=1)
    fin = np.all(np.isfinite(centres), axis=1) & np.isfinite(crad) & (crad < 0.05)
    centres, crad = centres[fin], crad[fin]
    if len(centres) < 3:
        return rejected(stem_id, "no_width")
    s_c = (centres - bottom) @ d

    def build(nsec):
        edges = np.linspace(0, length, nsec + 1)
        k = np.clip(np.searchsorted(edges, s_c, side="right") - 1, 0, nsec - 1)
        inside = (s_c >= 0) & (s_c <= length)
        secs, rmses = [], []
        for i in range(nsec):
            sel = inside & (k == i)
            c_mid = bottom + d * 0.5 * (edges[i] + edges[i + 1])
            if sel.any():
                model = bottom + np.outer(s_c[sel], d)
                rmse = float(np.sqrt(np.mean(np.sum((centres[sel] - model) ** 2, axis=1))))
                r_i = float(np.median(crad[sel]))
            else:
                rmse, r_i = float("nan"), float(np.median(crad))
            rmses.append(rmse)
            secs.append(Section(center_m=tuple(map(float, c_mid)), radius_m=r_i, length_m=length / nsec,
                                axis=tuple(map(float, d)), rmse_m=0.0 if np.isnan(rmse) else rmse))
        return tuple(secs), (float(np.nanmax(rmses)) if np.isfinite(rmses).any() else float("nan"))

    if n_sections is None:
        for nsec in range(params.min_sections, params.max_sections + 1):
            secs, max_rmse = build(nsec)
            if not max_rmse >= params.epsilon_m:
                break
    else:
        secs, max_rmse = build(n_sections)
    cut = bottom + d * params.cut_height_m
    view = cut / np.linalg.norm(cut)
    approach = view - (view @ d) * d
    approach /= np.linalg.norm(approach)
    return StemModel(stem_id=stem_id, status="ok", top_m=tuple(map(float, top)), bottom_m=tuple(map(float, bottom)),
                     base_seen=True, sections=secs, max_rmse_m=max_rmse, length_m=length,
                     cut_point_m=tuple(map(float, cut)), approach=tuple(map(float, approach)),
                     cut_radius_m=secs[0].radius_m, cut_uncertainty_m=float("nan"))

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
   paper §2.6.4): each a local line through its axis points (its scatter's top eigenvector),
   RMSE_i the RMS offset of its axis points from its line; its radius from a line r(s) through its
   unoccluded bins, or from the stem's robust taper where it has no width or an occluder narrowed
   it (occluders only ever narrow the silhouette).
7. Cut point: on the section polyline at `cut_height_m` above the soil (below it if negative).
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass, field

import cv2
import numpy as np

from ys3am_edge.geometry import single_thread as blas1
from ys3am_edge.geometry.completion import CompletionParams, complete_at
from ys3am_edge.geometry.deproject import normalized_ray, normalized_rays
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
    # A seen base is taken from the ray through the mask's bottom end and the soil (laterally better)
    # only when it lies within this of the base the 3D axis line gives; else the line's is kept.
    base_ray_agreement_m: float = 0.03
    local_soil_radius_m: float = 0.05
    # A spear whose tip runs out of the top of the image (a tall, ripe spear under a low camera) is
    # modelled from its visible part, its length a lower bound (`StemModel.tip_seen` False); a mask
    # that meets the border elsewhere too (its base, a side near the base) or not at the top is
    # rejected: its cut point is not seen, or it is no upright stem (a blade lying into the view).
    # False: any mask on the border is rejected (the paper's rule).
    tip_out_of_view: bool = True
    # A mask within this fraction of its longer side (at least BORDER_MIN_PX; 0: none) of an edge
    # counts as on it: the segmenter resolves a box's crop at 64 px, so a mask's edge is uncertain by
    # ~1.5 crop pixels, and a stalk that runs out of the image can end a few pixels short of the edge.
    border_margin: float = 0.025
    completion: CompletionParams = field(default_factory=CompletionParams)


BORDER_MIN_PX = 2


def border_margin_px(fraction: float, width: int, height: int) -> int:
    """How near an image edge (pixels) a mask `width` x `height` counts as on it."""
    if fraction <= 0:
        return 0
    return max(BORDER_MIN_PX, int(math.ceil(fraction * max(width, height) - 1e-9)))


def params_from_config(cfg) -> GeometryParams:
    """GeometryParams from a validated Config (its [geometry] and [harvest] tables)."""
    g = cfg.geometry
    return GeometryParams(cut_height_m=cfg.harvest.cut_height_m, epsilon_m=g.epsilon_m,
                          min_sections=min(g.min_sections, g.max_sections), max_sections=g.max_sections,
                          min_depth_pixels=g.min_depth_pixels, tip_out_of_view=g.tip_out_of_view,
                          border_margin=g.border_margin,
                          completion=CompletionParams(max_distance_m=g.max_distance_m,
                                                      max_iterations=g.completion_iterations))


def rejected(stem_id: int, reason: str) -> StemModel:
    return StemModel(stem_id=stem_id, status=reason)


# Speed (issue 13): a spear is ~50 bins and ~1000-6000 pixels, so numpy's fixed cost per call
# (1-20 us) is most of the time. The hot path therefore makes few numpy calls: the spears of a
# frame share them (`model_stems_pixels`: their pixels and then their points stacked, per-spear
# sums as products with a one-hot matrix), 3-vector and 3x3 work is done in Python floats
# (closed-form eigenvectors instead of np.linalg.eigh), grouped medians sort one composite key
# instead of np.lexsort. The results equal the straightforward code's to ~1e-12 m
# (tests/test_geometry_speed.py; `ys3am-edge eval geometry` unchanged).

def _minor_axis_2d(sxx: float, sxy: float, syy: float) -> tuple[float, float]:
    """Unit eigenvector of the smaller eigenvalue of [[sxx, sxy], [sxy, syy]] in closed form, with
    its larger component negative: the orientation np.linalg.eigh gave, so that the bins along the
    major axis start from the same end of the mask as before."""
    h = 0.5 * (sxx - syy)
    rt = math.hypot(h, sxy)
    if rt == 0.0:  # isotropic: any axis
        return 0.0, -1.0
    x, y = (sxy, -(h + rt)) if h >= 0 else (h - rt, sxy)  # the row of A - lambda I without cancellation
    nrm = math.hypot(x, y)
    x, y = x / nrm, y / nrm
    if (x if abs(x) >= abs(y) else y) > 0:
        x, y = -x, -y
    return x, y


def _top_eigen(cxx: float, cxy: float, cxz: float, cyy: float, cyz: float, czz: float
               ) -> tuple[tuple[float, float, float], float] | None:
    """Unit eigenvector and eigenvalue of the largest eigenvalue of a symmetric 3x3 scatter matrix,
    in closed form: the eigenvalue by the trigonometric formula, the vector as the longest cross
    product of two rows of C - lambda I (exact for a simple eigenvalue; a line's scatter has a large
    gap). None when the largest eigenvalue is (nearly) repeated: the caller asks np.linalg.eigh."""
    m = (cxx + cyy + czz) / 3.0
    a0 = cxx - m
    d0 = cyy - m
    f0 = czz - m
    p2 = (a0 * a0 + d0 * d0 + f0 * f0 + 2.0 * (cxy * cxy + cxz * cxz + cyz * cyz)) / 6.0
    if not p2 > 0.0:
        return None
    p = math.sqrt(p2)
    r = (a0 * (d0 * f0 - cyz * cyz) - cxy * (cxy * f0 - cyz * cxz) + cxz * (cxy * cyz - d0 * cxz)) / (2.0 * p2 * p)
    if r > 1.0:
        r = 1.0
    elif r < -1.0:
        r = -1.0
    lam = m + 2.0 * p * math.cos(math.acos(r) / 3.0)
    x0 = cxx - lam
    y1 = cyy - lam
    z2 = czz - lam
    # the cross products of the rows of C - lambda I, pairwise; the longest is the best conditioned
    ax, ay, az = cxy * cyz - cxz * y1, cxz * cxy - x0 * cyz, x0 * y1 - cxy * cxy
    bx, by, bz = cxy * z2 - cxz * cyz, cxz * cxz - x0 * z2, x0 * cyz - cxy * cxz
    cx, cy, cz = y1 * z2 - cyz * cyz, cyz * cxz - cxy * z2, cxy * cyz - y1 * cxz
    na = ax * ax + ay * ay + az * az
    nb = bx * bx + by * by + bz * bz
    nc = cx * cx + cy * cy + cz * cz
    if na >= nb and na >= nc:
        best, vx, vy, vz = na, ax, ay, az
    elif nb >= nc:
        best, vx, vy, vz = nb, bx, by, bz
    else:
        best, vx, vy, vz = nc, cx, cy, cz
    l2 = lam * lam
    if not best > 1e-12 * l2 * l2:  # (float ** raises on overflow)
        return None
    s = 1.0 / math.sqrt(best)
    return (vx * s, vy * s, vz * s), lam


def _linefit_small(x: list, y: list) -> tuple[float, float]:
    """Least-squares slope and intercept of y = a x + b for a few values, in Python floats."""
    n = len(x)
    xm, ym = sum(x) / n, sum(y) / n
    sxx = sum((a - xm) * (a - xm) for a in x)
    a = sum((a - xm) * (b - ym) for a, b in zip(x, y)) / sxx if sxx > 0 else 0.0
    return a, ym - a * xm


def _median(x: np.ndarray) -> float:
    """np.median without its fixed overhead (it dominates on the ~100 values used here)."""
    n = len(x)
    part = np.partition(x, [(n - 1) // 2, n // 2])
    return 0.5 * float(part[(n - 1) // 2] + part[n // 2])


class _Groups:
    """Points of several spears stacked, spear i's at bounds[i]:bounds[i + 1]. Per-spear sums are
    one product with the spears' one-hot matrix, per-spear values reach the points by `spread`;
    with one spear both reduce to plain array operations."""

    __slots__ = ("n", "bounds", "ids", "_onehot")

    def __init__(self, counts):
        counts = [int(c) for c in counts]
        self.n = len(counts)
        self.bounds = [0]
        for c in counts:
            self.bounds.append(self.bounds[-1] + c)
        self.ids = np.repeat(np.arange(self.n), counts) if self.n > 1 else np.zeros(self.bounds[-1], np.intp)
        self._onehot = None

    @property
    def onehot(self) -> np.ndarray:
        if self._onehot is None:
            L = self.bounds[-1]
            self._onehot = np.zeros((self.n, L))
            self._onehot[self.ids, np.arange(L)] = 1.0
        return self._onehot

    def counts(self) -> list:
        b = self.bounds
        return [b[i + 1] - b[i] for i in range(self.n)]

    def subset(self, mask: np.ndarray) -> _Groups:
        """The groups of the points where `mask` (kept in order)."""
        if self.n == 1:
            return _Groups([int(np.count_nonzero(mask))])
        return _Groups(np.bincount(self.ids[mask], minlength=self.n).tolist())

    def spread(self, values) -> np.ndarray:
        """Per-spear values (a list or array, one row each) at every point."""
        a = np.asarray(values, np.float64)
        return a[0] if self.n == 1 else a[self.ids]

    def rowdot(self, X: np.ndarray, per_spear) -> np.ndarray:
        """X[j] . v[spear of j] for (L, 3) points X and one 3-vector per spear."""
        if self.n == 1:
            return X @ np.asarray(per_spear[0], np.float64)
        return np.einsum("ij,ij->i", X, self.spread(per_spear))

    def sums(self, values: np.ndarray) -> list:
        """Per-spear sums of a per-point array."""
        if self.n == 1:
            return [float(values.sum())]
        return np.bincount(self.ids, values, self.n).tolist()


_PAIR_I = np.array([0, 0, 0, 1, 1, 2])
_PAIR_J = np.array([0, 1, 2, 1, 2, 2])


def _moment_terms(X: np.ndarray) -> np.ndarray:
    """Per point [1, x, y, z, xx, xy, xz, yy, yz, zz]: summed per spear (a product with the one-hot
    matrix) they give count, sums and second moments."""
    F = np.empty((len(X), 10))
    F[:, 0] = 1.0
    F[:, 1:4] = X
    F[:, 4:] = X[:, _PAIR_I] * X[:, _PAIR_J]
    return F


def _moments(F: np.ndarray, grp: _Groups, weight: np.ndarray | None = None) -> list:
    """Per spear the sums of the moment terms F (optionally only where `weight` is 1)."""
    if grp.n == 1:
        return [blas1.vecmat(np.ones(len(F)) if weight is None else weight, F).tolist()]  # (sum along axis 0 is slow)
    oh = grp.onehot if weight is None else grp.onehot * weight
    return blas1.matmul(oh, F).tolist()


def _axis(m: list) -> tuple[list, list, float, float]:
    """Centre, unit principal direction, its eigenvalue and the total scatter (the trace) of the
    points of one moments row."""
    c0 = m[0]
    mx, my, mz = m[1] / c0, m[2] / c0, m[3] / c0
    cxx, cxy, cxz = m[4] - m[1] * mx, m[5] - m[1] * my, m[6] - m[1] * mz
    cyy, cyz, czz = m[7] - m[2] * my, m[8] - m[2] * mz, m[9] - m[3] * mz
    got = _top_eigen(cxx, cxy, cxz, cyy, cyz, czz)
    if got is None:
        w, v = np.linalg.eigh(np.array([[cxx, cxy, cxz], [cxy, cyy, cyz], [cxz, cyz, czz]]))
        return [mx, my, mz], v[:, -1].tolist(), float(w[-1]), cxx + cyy + czz
    return [mx, my, mz], list(got[0]), got[1], cxx + cyy + czz


def _group_medians(values: np.ndarray, ids: np.ndarray, n: int) -> list:
    """np.median of `values` per group 0..n-1 (nan for an empty group): one argsort of group +
    value scaled into [0, 0.5] (groups apart, values in order)."""
    if n == 1:
        return [_median(values)] if len(values) else [math.nan]
    if not len(values):
        return [math.nan] * n
    lo = values.min()
    span = 2.0 * (values.max() - lo)
    key = ids + (values - lo) / span if span > 0 else ids
    v = values[key.argsort()].tolist()
    counts = np.bincount(ids, minlength=n).tolist()
    out, start = [], 0
    for c in counts:
        out.append(0.5 * (v[start + (c - 1) // 2] + v[start + c // 2]) if c else math.nan)
        start += c
    return out


def _robust_lines(p: np.ndarray, grp: _Groups, floor_m: float) -> tuple[list, list, np.ndarray]:
    """Per spear the centre, unit direction and inlier mask of a 3D line through its points p
    (principal axis; points further than 3 MAD, and at least `floor_m`, from it are dropped: the
    floor keeps the ends of a bent spear, whose sagitta reaches ~1 cm, while an occluder's depth is
    several cm off). Two rounds at most; a spear whose inliers do not change stops after one."""
    n = grp.n
    F = _moment_terms(p)
    keep = np.ones(len(p), bool)
    active = [True] * n
    cen: list = [None] * n
    dirs: list = [None] * n
    for it in range(2):
        mom = _moments(F, grp, keep if it else None)
        for i in range(n):
            if active[i]:
                cen[i], dirs[i], _, _ = _axis(mom[i])
        q = p - grp.spread(cen)
        t = grp.rowdot(q, dirs)
        # distance from the line, |q x d|, as sqrt(|q|^2 - (q.d)^2): r is ~1 mm against |q| <~ 0.1 m,
        # so the cancellation costs ~1e-15 m
        r = np.sqrt(np.maximum(np.einsum("ij,ij->i", q, q) - t * t, 0.0))
        rk, ik = (r, grp.ids) if it == 0 else (r[keep], grp.ids[keep])
        med = _group_medians(rk, ik, n)
        dev = np.abs(rk - (med[0] if n == 1 else np.array(med)[ik]))
        mad = _group_medians(dev, ik, n)
        thr = [max(m + 3 * 1.4826 * (a + 1e-9), floor_m) for m, a in zip(med, mad)]
        new = r < grp.spread(thr)
        if n == 1:
            n_new, changed = [int(np.count_nonzero(new))], [int(np.count_nonzero(new != keep))]
        else:
            n_new = np.bincount(grp.ids, new, n).tolist()
            changed = np.bincount(grp.ids, new != keep, n).tolist()
        update = []
        for i in range(n):
            if active[i]:
                if n_new[i] < 3 or changed[i] == 0:
                    active[i] = False
                else:
                    update.append(i)
        if not update:
            break
        if len(update) == n:
            keep = new
        else:
            upd = np.zeros(n, bool)
            upd[update] = True
            keep = np.where(upd[grp.ids], new, keep)
    return cen, dirs, keep


def _sections(A: np.ndarray, s: np.ndarray, r: np.ndarray, grp: _Groups, which: list, s_bot: list,
              s_top: list, n: int, centre: list, d: list) -> list:
    """N sections between s_bot and s_top of the axis points A (parameter s along d from centre)
    of the spears `which`. Per spear: centres, directions (lists of n 3-lists), radii, rmse (lists of
    n; rmse nan where a section has fewer than 3 points, its centre and direction then from the
    global line) and the n + 1 edges. All sections' moments are one product (the sections' one-hot
    matrix times the points' moment terms); each section's line is its scatter's top eigenvector
    and RMSE_i^2 = (trace - top eigenvalue) / count, so no second pass over the points."""
    G = len(which)
    edges = []
    for w in which:
        step = (s_top[w] - s_bot[w]) / n
        edges.append([i * step + s_bot[w] for i in range(n)] + [s_top[w]])  # np.linspace's arithmetic
    if grp.n == 1:
        gi = None
        X, si, rk = A, s, r
        E = np.array(edges[0])
        inside = (si >= E[0]) & (si <= E[n])
        if not inside.all():
            X, si, rk = X[inside], si[inside], rk[inside]
        k = E.searchsorted(si, side="right") - 1
        np.minimum(k, n - 1, out=k)  # s == s_top
        combo = k
    else:
        lut = np.full(grp.n, -1)
        lut[which] = np.arange(G)
        gi = lut[grp.ids]
        E = np.array(edges)[np.maximum(gi, 0)]
        inside = (gi >= 0) & (s >= E[:, 0]) & (s <= E[:, n])
        X, si, rk, gi, E = A[inside], s[inside], r[inside], gi[inside], E[inside]
        # the section index as np.searchsorted(edges, s, "right") - 1, clipped to n - 1
        k = np.count_nonzero(E[:, 1:n] <= si[:, None], axis=1)
        combo = gi * n + k
    L = len(combo)
    onehot = np.zeros((G * n, L))
    onehot[combo, np.arange(L)] = 1.0
    origin = centre[which[0]] if G == 1 else np.asarray(centre)[which][gi]
    mom = blas1.matmul(onehot, _moment_terms(X - origin)).tolist()
    cen_all, dir_all, rmse_all = [], [], []
    for j in range(G * n):
        w, i = which[j // n], j % n
        cl, dl = centre[w], d[w]
        m = mom[j]
        c0 = m[0]
        mid = 0.5 * (edges[j // n][i] + edges[j // n][i + 1])
        if c0 < 3:
            cen_all.append([cl[0] + mid * dl[0], cl[1] + mid * dl[1], cl[2] + mid * dl[2]])
            dir_all.append(list(dl))
            rmse_all.append(math.nan)
            continue
        (mx, my, mz), (lx, ly, lz), lam, trace = _axis(m)
        sg = lx * dl[0] + ly * dl[1] + lz * dl[2]
        sg = 1.0 if sg > 0 else (-1.0 if sg < 0 else 0.0)
        lx, ly, lz = lx * sg, ly * sg, lz * sg
        dir_all.append([lx, ly, lz])
        # The section centre: its local line at the section's mid parameter.
        t_mid = (mid * dl[0] - mx) * lx + (mid * dl[1] - my) * ly + (mid * dl[2] - mz) * lz
        cen_all.append([cl[0] + mx + t_mid * lx, cl[1] + my + t_mid * ly, cl[2] + mz + t_mid * lz])
        rmse_all.append(math.sqrt(max(trace - (lam if sg else 0.0), 0.0) / c0))
    # Radius at each section's middle from a straight line r(s) through its bins (the stem tapers,
    # fast in the head), after dropping bins an occluder narrowed (under 85 % of the section's
    # 70th percentile); sections with under 3 such bins keep the percentile itself. (Every bin
    # here has a finite width: its depth is a finite median under the distance threshold.)
    counts = [int(m[0]) for m in mom]
    rs = rk[np.lexsort((rk, combo))]  # by section, then radius
    pick, start = [], 0
    for c in counts:
        pick.append(start + min(int(0.7 * (c - 1) + 0.5), c - 1) if c else 0)
        start += c
    upper = rs[pick].tolist() if L else [math.nan] * (G * n)
    upper = [u if c else math.nan for u, c in zip(upper, counts)]
    thr = 0.85 * np.array([u if c else math.inf for u, c in zip(upper, counts)])
    use = (rk >= thr[combo]).astype(np.float64)
    terms = np.empty((L, 5))
    terms[:, 0] = use
    np.multiply(si, use, out=terms[:, 1])
    np.multiply(si, terms[:, 1], out=terms[:, 2])
    np.multiply(rk, use, out=terms[:, 3])
    np.multiply(si, terms[:, 3], out=terms[:, 4])
    radii = []
    for j, (c, S1, S2, R1, SR) in enumerate(blas1.matmul(onehot, terms).tolist()):
        den = c * S2 - S1 * S1
        if c >= 3 and abs(den) > 1e-18:
            slope = (c * SR - S1 * R1) / den
            e = edges[j // n]
            radii.append((R1 - slope * S1) / c + slope * (0.5 * (e[j % n] + e[j % n + 1])))
        else:
            radii.append(upper[j])
    return [(cen_all[g * n:(g + 1) * n], dir_all[g * n:(g + 1) * n], radii[g * n:(g + 1) * n],
             rmse_all[g * n:(g + 1) * n], edges[g]) for g in range(G)]


def _walk_to_height(poly: list, n_up: list, offset: float, height: float) -> tuple[list, int]:
    """Point on a bottom-to-top polyline (list of 3-lists) at `height` above the plane n_up . p +
    offset = 0, and the segment it is on. Below the first vertex (negative heights) the first
    segment is extended."""
    h = [p[0] * n_up[0] + p[1] * n_up[1] + p[2] * n_up[2] + offset for p in poly]
    h0 = h[0]
    h = [x - h0 for x in h]
    k = int(np.searchsorted(np.array(h), height))
    k = min(max(k, 1), len(poly) - 1)
    dh = h[k] - h[k - 1]
    f = (height - h[k - 1]) / dh if abs(dh) > 1e-9 else 0.0
    a, b = poly[k - 1], poly[k]
    return [a[j] + f * (b[j] - a[j]) for j in range(3)], k - 1


def stem_roi(us: np.ndarray, vs: np.ndarray, shape: tuple[int, int]) -> tuple[tuple[int, int, int, int], np.ndarray]:
    """The region a spear's depth is completed in: its pixels' bounding box grown by 6 px, clipped
    to the image, as (x0, x1, y0, y1) and the spear's mask inside it. (The model itself completes on
    the bounding box without the margin, which gives the same depth: `completion.complete_at`.)"""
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


COS35 = math.cos(math.radians(35.0))


def _dot3(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


SOIL_CELL_M = 0.05  # the local soil points are kept ordered by cells of this size in (y, x)


def _cell(c: np.ndarray) -> np.ndarray:
    """Cell index along one axis, clipped to [0, 127] (+-3.2 m)."""
    return np.clip(np.floor(c / SOIL_CELL_M) + 64, 0, 127).astype(np.int16)


def _soil_keys(points: np.ndarray) -> np.ndarray:
    return _cell(points[:, 1]) * 128 + _cell(points[:, 0])


_SOIL_INDEX: tuple = (lambda: None, None, None)  # (weakref to the points, their cells, points in that order)


def order_soil_points(points: np.ndarray) -> np.ndarray:
    """Soil points ordered by their (y, x) cell (a stable counting sort of small ints, not a float
    sort), and remembered as `_soil_index`'s current array: the frame's stems then find it ready."""
    global _SOIL_INDEX
    keys = _soil_keys(points)
    order = np.argsort(keys, kind="stable")
    out = np.ascontiguousarray(points[order], np.float64)
    _SOIL_INDEX = (weakref.ref(out), keys[order], out)
    return out


def _soil_index(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The soil points in cell order, and their cells. Kept for the last array seen (a frame's
    spears share one; fit_soil returns them in order already, so building it is one check)."""
    global _SOIL_INDEX
    ref, keys, pts = _SOIL_INDEX
    if ref() is not points:
        pts = np.asarray(points, np.float64)
        keys = _soil_keys(pts)
        if len(keys) > 1 and not (keys[1:] >= keys[:-1]).all():
            order = np.argsort(keys, kind="stable")
            pts, keys = pts[order], keys[order]
        try:
            _SOIL_INDEX = (weakref.ref(points), keys, pts)
        except TypeError:  # not an ndarray: no cache
            pass
    return keys, pts


def _local_soil(points: np.ndarray, guesses: list, radius: float, n_up: np.ndarray, pd: float,
                min_points: int = 20) -> list:
    """For each guessed base point the median height above the plane (n_up, pd) of the soil points
    within `radius` of it, or None with fewer than `min_points` there. Each guess looks only at the
    cells its (x, y) square touches (one run of cells per cell row); all guesses' candidates are
    tested in one pass."""
    keys, pts = _soil_index(points if isinstance(points, np.ndarray) else np.asarray(points, np.float64))
    g = np.asarray(guesses, np.float64)
    G = len(g)

    def cell(c: float) -> int:  # _cell of one value, in Python floats (the same arithmetic)
        return min(max(math.floor(c / SOIL_CELL_M) + 64, 0), 127)

    lo_k, hi_k, owner = [], [], []
    for i, (gx, gy, _) in enumerate(guesses):
        if not (math.isfinite(gx) and math.isfinite(gy)):
            continue
        x0, x1 = cell(gx - radius), cell(gx + radius)
        for cy in range(cell(gy - radius), cell(gy + radius) + 1):
            lo_k.append(cy * 128 + x0)
            hi_k.append(cy * 128 + x1)
            owner.append(i)
    if not lo_k:
        return [None] * G
    lo = keys.searchsorted(lo_k, side="left").tolist()
    hi = keys.searchsorted(hi_k, side="right").tolist()
    lens = [b - a for a, b in zip(lo, hi)]
    band = np.concatenate([pts[a:b] for a, b in zip(lo, hi)]) if len(lo) > 1 else pts[lo[0]:hi[0]]
    if G == 1:
        dd = band - g[0]
        near = band[np.einsum("ij,ij->i", dd, dd) < radius * radius]
        return [_median(blas1.matmul(near, n_up) + pd) if len(near) >= min_points else None]
    gid = np.repeat(np.array(owner), lens)
    dd = band - g[gid]
    inside = np.einsum("ij,ij->i", dd, dd) < radius * radius
    h = blas1.matmul(band[inside], n_up) + pd
    gid = gid[inside]
    counts = np.bincount(gid, minlength=G).tolist()
    med = _group_medians(h, gid, G)
    return [m if c >= min_points else None for m, c in zip(med, counts)]


def model_stem_pixels(stem_id: int, us: np.ndarray, vs: np.ndarray, depth_m: np.ndarray, intr: Intrinsics,
                      plane: np.ndarray | None, params: GeometryParams = GeometryParams(),
                      soil_points: np.ndarray | None = None, n_sections: int | None = None) -> StemModel:
    """`model_stem` for a spear given as its pixel coordinates (columns us, rows vs)."""
    return model_stems_pixels([(stem_id, us, vs)], depth_m, intr, plane, params, soil_points, n_sections)[0]


def model_stems_pixels(spears: list, depth_m: np.ndarray, intr: Intrinsics, plane: np.ndarray | None,
                       params: GeometryParams = GeometryParams(), soil_points: np.ndarray | None = None,
                       n_sections: int | None = None) -> list[StemModel]:
    """`model_stem_pixels` for several spears of one frame, `spears` a list of (stem_id, us, vs):
    the same models, but the pixel-level steps (2D axis, bins, bin medians, ridge points) run once
    over all spears' pixels and the point-level ones (lines, sections, taper, local soil) once over
    all spears' points, since numpy's cost per call, not per element, dominates at a spear's size.
    The completion and the scalar decisions stay per spear."""
    H, W = depth_m.shape
    out: list = [None] * len(spears)
    plane_ok = plane is not None and bool(np.all(np.isfinite(plane)))
    live = []  # (slot, stem_id, us, vs, z)
    for slot, (stem_id, us, vs) in enumerate(spears):
        n_px = len(us)
        if n_px == 0:
            out[slot] = rejected(stem_id, "empty_mask")
            continue
        if n_px < params.min_mask_pixels:
            out[slot] = rejected(stem_id, "mask_too_small")
            continue
        if us.dtype == vs.dtype == np.int32 and us.flags.c_contiguous and vs.flags.c_contiguous:
            # one call for both ends (spear_pixels gives int32)
            umin, umax = (int(x) for x in cv2.minMaxLoc(us)[:2])
            vmin, vmax = (int(x) for x in cv2.minMaxLoc(vs)[:2])
        else:
            umin, umax, vmin, vmax = int(us.min()), int(us.max()), int(vs.min()), int(vs.max())
        border = None
        m = border_margin_px(params.border_margin, umax - umin, vmax - vmin)
        lo_u, lo_v, hi_u, hi_v = m, m, W - 1 - m, H - 1 - m
        if umin <= lo_u or vmin <= lo_v or umax >= hi_u or vmax >= hi_v:
            if not params.tip_out_of_view or vmin > lo_v:  # a tip leaves an upright camera's view at the top
                out[slot] = rejected(stem_id, "touches_border")
                continue
            border = (us <= lo_u) | (vs <= lo_v) | (us >= hi_u) | (vs >= hi_v)  # which end: decided at the top
        if not plane_ok:
            out[slot] = rejected(stem_id, "no_soil_plane")
            continue
        # Completion on the mask's bounding box (the same depth as with the 6 px margin of stem_roi).
        w = umax - umin + 1
        flat = (vs - vmin) * w + (us - umin)
        roi = np.zeros((vmax - vmin + 1, w), np.uint8)
        roi.ravel()[flat] = 1
        z, n_seed = complete_at(depth_m[vmin:vmax + 1, umin:umax + 1], roi, flat, params.completion)
        if n_seed < params.min_depth_pixels:
            out[slot] = rejected(stem_id, "too_few_depth")
            continue
        # The 2D analysis (bins, widths, the mask's far end) uses every mask pixel; depth only where
        # the completion reached (a spear in another object's stereo shadow can lack it for most of
        # its length, and its mask still says where it goes).
        if np.count_nonzero(z) < params.min_depth_pixels:  # (z >= 0)
            out[slot] = rejected(stem_id, "too_few_depth")
            continue
        live.append((slot, stem_id, us, vs, z, border))
    if not live:
        return out
    plane = np.asarray(plane, np.float64)
    S = len(live)
    counts = [len(x[2]) for x in live]
    px0 = [0]
    for c in counts:
        px0.append(px0[-1] + c)  # each spear's pixels px0[i]:px0[i + 1]
    N = px0[-1]
    if S == 1:
        _, _, us_a, vs_a, z_a, _ = live[0]

        def rep(a):  # a per-spear value at each of its pixels (a scalar broadcasts)
            return a[0]
    else:
        us_a = np.concatenate([x[2] for x in live])
        vs_a = np.concatenate([x[3] for x in live])
        z_a = np.concatenate([x[4] for x in live])
        cnt_a = np.array(counts)

        def rep(a):
            return a.repeat(cnt_a)

    # 2D principal axis of each spear and bins along it: each spear's 2x2 scatter and rotation are
    # one small product on its slice of the stacked, centred coordinates.
    cu = [float(x[2].sum()) / len(x[2]) for x in live]
    cv = [float(x[3].sum()) / len(x[3]) for x in live]
    Q = np.empty((2, N))
    np.subtract(us_a, rep(np.array(cu)), out=Q[0])
    np.subtract(vs_a, rep(np.array(cv)), out=Q[1])
    ST = np.empty((2, N))
    n2x, n2y, i_min, i_max, smin, border_s = [], [], [], [], [], []
    for i in range(S):
        q = Q[:, px0[i]:px0[i + 1]]
        (suu, suv), (_, svv) = blas1.gram(q).tolist()
        x, y = _minor_axis_2d(suu, suv, svv)
        n2x.append(x)
        n2y.append(y)
        ST[:, px0[i]:px0[i + 1]] = blas1.matmul_cols(np.array([[y, -x], [x, y]]), q)  # rows: along e, across
        part = ST[0, px0[i]:px0[i + 1]]
        a, b = int(part.argmin()), int(part.argmax())
        i_min.append(a)
        i_max.append(b)
        smin.append(float(part[a]))
        bd = live[i][5]
        if bd is not None:  # where along the spear the mask meets the border, and the spear's extent
            sb = part[bd]
            border_s.append((float(sb.min()), float(sb.max()), float(part[a]), float(part[b])))
        else:
            border_s.append(None)
    ex, ey = n2y, [-a for a in n2x]
    s_px, t_px = ST[0], ST[1]
    smin_a = np.array(smin)
    b_loc = ((s_px - rep(smin_a)) / params.bin_px).astype(np.intp)  # >= 0: truncation is floor
    nb = [int(b_loc[px0[i] + i_max[i]]) + 1 for i in range(S)]
    off = np.array([0, *np.cumsum(nb).tolist()])  # each spear's bins off[i]:off[i + 1]
    NB = int(off[-1])
    b = b_loc + rep(off[:-1]) if S > 1 else b_loc
    cnt = np.bincount(b, minlength=NB)
    tmin = np.full(NB, 1e300)  # +-1e300 rather than inf: an empty bin's sum below is 0, not nan
    tmax = np.full(NB, -1e300)
    np.minimum.at(tmin, b, t_px)
    np.maximum.at(tmax, b, t_px)
    tc = 0.5 * (tmin + tmax)
    width_px = cnt / params.bin_px
    band = np.maximum(1.0, 0.25 * width_px)
    central = (np.abs(t_px - tc[b]) <= band[b]) & (z_a > 0)
    # Median depth of each bin's central band: one sort of bin * 4 + depth (depth < 4 m and float32,
    # so the sum is exact in float64 and orders by bin, then depth), the other pixels sorted last
    # (cheaper than compacting them out with a random mask).
    key = np.sort(np.where(central, b * 4.0 + z_a, np.inf))
    ccnt = np.bincount(b, central, NB).astype(np.intp)
    starts = ccnt.cumsum() - ccnt
    ccnt[off[:-1]] = 0  # end bins are partial
    ccnt[off[1:] - 1] = 0
    idx = ccnt.nonzero()[0]
    st, cc = starts[idx], ccnt[idx]
    zg = 0.5 * ((key[st + (cc - 1) // 2] - 4.0 * idx) + (key[st + cc // 2] - 4.0 * idx))
    bin0 = idx.searchsorted(off).tolist()  # each spear's good bins bin0[i]:bin0[i + 1] of idx
    if S == 1:
        def per_bin(a):
            return a[0]
        local = idx
    else:
        nbin = np.diff(bin0)

        def per_bin(a):
            return a.repeat(nbin)
        local = idx - per_bin(off[:-1])
    s_c = per_bin(smin_a) + (local + 0.5) * params.bin_px
    tci = tc[idx]
    xr, yr = normalized_rays(per_bin(np.array(cu)) + s_c * per_bin(np.array(ex)) + tci * per_bin(np.array(n2x)),
                             per_bin(np.array(cv)) + s_c * per_bin(np.array(ey)) + tci * per_bin(np.array(n2y)), intr)
    P = np.empty((len(idx), 3))
    np.multiply(xr, zg, out=P[:, 0])
    np.multiply(yr, zg, out=P[:, 1])
    P[:, 2] = zg
    # Metres per pixel across the axis at unit depth.
    mpp = np.hypot(np.array(n2x) / intr.fx, np.array(n2y) / intr.fy)
    wi = width_px[idx]
    mb = per_bin(mpp)
    r = 0.5 * wi * zg * mb
    r = 0.5 * wi * (zg + r) * mb  # the silhouette is at the axis' depth
    items, slots, rows = [], [], []
    for i, (slot, stem_id, us, vs, _, _) in enumerate(live):
        if nb[i] < 4:
            out[slot] = rejected(stem_id, "too_short")
            continue
        j0, j1 = bin0[i], bin0[i + 1]
        if j1 - j0 < 3:
            out[slot] = rejected(stem_id, "too_few_depth")
            continue
        o0, o1 = int(off[i]), int(off[i + 1])
        items.append((stem_id, us, vs, s_px[px0[i]:px0[i + 1]], b_loc[px0[i]:px0[i + 1]], i_min[i], i_max[i],
                      smin[i], cu[i], cv[i], ex[i], ey[i], n2x[i], n2y[i], tc[o0:o1], cnt[o0:o1], border_s[i]))
        slots.append(slot)
        rows.append((j0, j1))
    if not items:
        return out
    if len(rows) < S:  # some spears were rejected: keep the ridge points of the others
        take = np.zeros(len(idx), bool)
        for j0, j1 in rows:
            take[j0:j1] = True
        P, r, s_c = P[take], r[take], s_c[take]
    with np.errstate(divide="ignore", invalid="ignore"):
        models = _finish_batch(items, P, r, s_c, _Groups([j1 - j0 for j0, j1 in rows]), plane, intr, params,
                               soil_points, n_sections)
    for slot, m in zip(slots, models):
        out[slot] = m
    return out


def _finish_batch(items: list, P: np.ndarray, r: np.ndarray, s_c: np.ndarray, grp: _Groups, plane: np.ndarray,
                  intr: Intrinsics, params: GeometryParams, soil_points, n_sections) -> list[StemModel]:
    """Steps 3-7 for spears `items` (their 2D analysis), from their ridge points P, radii r and bin
    positions s_c, stacked as `grp` says: the point-level steps for all spears at once, the scalar
    decisions per spear."""
    G = grp.n
    out: list = [None] * G
    n_up = plane[:3]
    nu = n_up.tolist()
    pd = float(plane[3])
    # The ridge line only sets the viewing angle of the push below; one unweighted fit suffices
    # (the robust fit follows, on the axis points).
    ridge = [_axis(m)[1] for m in _moments(_moment_terms(P), grp)]
    for i, d in enumerate(ridge):
        dn = _dot3(d, nu)
        if dn < 0:
            ridge[i] = d = [-x for x in d]
        if abs(dn) < 0.17:  # within 10 degrees of lying on the soil
            out[i] = rejected(items[i][0], "axis_parallel_to_soil")
    # Push each ridge point back along its ray by r / sin(ray, axis) onto the axis.
    dist = np.sqrt(np.einsum("ij,ij->i", P, P))
    cos_a = grp.rowdot(P, ridge) / dist
    sin_a = np.sqrt(np.maximum(1.0 - cos_a * cos_a, 0.0))
    A = P * (1.0 + r / (np.maximum(sin_a, 0.3) * dist))[:, None]
    centre, dirs, keep = _robust_lines(A, grp, 0.012)
    for i, d in enumerate(dirs):
        if _dot3(d, nu) < 0:
            dirs[i] = [-x for x in d]
    gk = grp.subset(keep)
    A, r, s2 = A[keep], r[keep], s_c[keep]
    s_ax = gk.rowdot(A - gk.spread(centre), dirs)

    # Top: beyond the last bin with depth, the mask goes on to the apex; that extra length in
    # pixels is converted with the local metres-per-pixel along the axis (from the 3D spacing of
    # the top bins). Meeting the apex pixel's ray with the axis would be ill-conditioned when the
    # camera looks down along the spear.
    counts = gk.counts()
    m2 = [a / c for a, c in zip(gk.sums(s2), counts)]
    ma = [a / c for a, c in zip(gk.sums(s_ax), counts)]
    tdot = gk.sums((s2 - gk.spread(m2)) * (s_ax - gk.spread(ma)))
    step_abs = np.abs(s_ax[1:] - s_ax[:-1])
    cum = [0.0, *step_abs.cumsum().tolist()]
    s2l, sal = s2.tolist(), s_ax.tolist()
    st = []  # per spear: top_up, s_top, far pixel, i_end, ax_min, ax_max
    lo_thr = []
    for i in range(G):
        a, b = gk.bounds[i], gk.bounds[i + 1]
        stem_id, us, vs, s_px, _, i_min, i_max = items[i][:7]
        cl, dl = centre[i], dirs[i]
        L2 = b - a
        top_up = tdot[i] >= 0  # the top is at the far end of s
        bs = items[i][16]
        if bs is not None and out[i] is None:
            # On the border only in its upper half (the tip's end): the tip ran out of the image.
            lo_b, hi_b, s0, s1 = bs
            half = 0.5 * (s1 - s0)
            if not ((lo_b - s0 >= half) if top_up else (s1 - hi_b >= half)):
                out[i] = rejected(stem_id, "touches_border")
        m_top = max(3, L2 // 3)
        if top_up:
            p0, p1 = b - m_top, b
        else:
            p0, p1 = a, a + m_top
        ds2 = s2l[p1 - 1] - s2l[p0]
        m_per_px = (cum[p1 - 1] - cum[p0]) / max(ds2, 1e-9)
        i_far, i_end = (i_max, i_min) if top_up else (i_min, i_max)
        last = b - 1 if top_up else a
        extra_px = max((float(s_px[i_far]) - s2l[last]) * (1.0 if top_up else -1.0), 0.0)
        s_last = sal[last]
        s_top = s_last + extra_px * m_per_px
        # Where the camera sees the spear from the side, meeting the far-end pixel's ray with the axis
        # is exact for a straight spear and does not assume a constant scale over a long extension.
        uf, vf = float(us[i_far]), float(vs[i_far])
        rx, ry = normalized_ray(uf, vf, intr)
        rn = math.sqrt(rx * rx + ry * ry + 1.0)
        ray = (rx / rn, ry / rn, 1.0 / rn)
        cos_ra = _dot3(ray, dl)
        if abs(cos_ra) < COS35 and extra_px > 0:
            # Closest point on the line centre + s d to the ray t * ray.
            s_ray = (cos_ra * _dot3(ray, cl) - _dot3(dl, cl)) / (1.0 - cos_ra * cos_ra)
            if s_ray > s_last:
                s_top = s_ray
        ax = sal[a:b]
        ax_min, ax_max = min(ax), max(ax)
        st.append((top_up, s_top, uf, vf, i_end, ax_min))
        lo_thr.append(ax_min + max(0.35 * (ax_max - ax_min), 0.03))

    # Bottom: the axis meets the soil. The line through the lowest third of the visible axis is
    # extended (a bent spear's base follows its lower part, not its overall line), to the soil
    # plane with its offset taken from the soil near the spear.
    lo = s_ax <= gk.spread(lo_thr)
    glo = gk.subset(lo)
    ok5 = [c >= 5 for c in glo.counts()]
    lo_line = [None] * G
    if any(ok5):
        if not all(ok5):
            lo &= np.asarray(ok5)[gk.ids]
            glo = gk.subset(lo)
        which = [i for i in range(G) if ok5[i]]
        sub = _Groups([c for c in glo.counts() if c])
        c_l, d_l, _ = _robust_lines(A[lo], sub, 0.004)
        for j, i in enumerate(which):
            lo_line[i] = (c_l[j], d_l[j])
    bases = []
    for i in range(G):
        cl, dl = centre[i], dirs[i]
        c_lo, d_lo = cl, dl
        if lo_line[i] is not None:
            c_l, d_l = lo_line[i]
            if _dot3(d_l, dl) < 0:
                d_l = [-x for x in d_l]
            if not (abs(_dot3(d_l, nu)) < 0.17 or _dot3(d_l, dl) < 0.9):
                c_lo, d_lo = c_l, d_l
        den_lo = _dot3(nu, d_lo)
        t_lo = -(_dot3(nu, c_lo) + pd) / den_lo
        bases.append((c_lo, d_lo, den_lo, t_lo))
    heights = [None] * G
    if soil_points is not None and len(soil_points):
        alive = [i for i in range(G) if out[i] is None]
        if alive:
            guesses = [[c[j] + t * dv[j] for j in range(3)] for c, dv, _, t in (bases[i] for i in alive)]
            for i, h in zip(alive, _local_soil(soil_points, guesses, params.local_soil_radius_m, n_up, pd)):
                heights[i] = h
    sec_in = []  # per spear still alive: s_bot, s_top, bottom, offset of the local plane, gap
    for i in range(G):
        if out[i] is not None:
            sec_in.append(None)
            continue
        stem_id, us, vs, s_px, b, i_min, i_max, smin, cu, cv, ex, ey, n2x, n2y, tc, cnt, _ = items[i]
        top_up, s_top, uf, vf, i_end, lowest = st[i]
        cl, dl = centre[i], dirs[i]
        c_lo, d_lo, den_lo, t_lo = bases[i]
        pd_l = pd
        if heights[i] is not None:
            pd_l = pd - heights[i]
            t_lo = -(_dot3(nu, c_lo) + pd_l) / den_lo
        bottom = [c_lo[j] + t_lo * d_lo[j] for j in range(3)]
        s_bot = _dot3([bottom[j] - cl[j] for j in range(3)], dl)
        if s_top - s_bot < params.min_length_m:
            out[i] = rejected(stem_id, "too_short")
            sec_in.append(None)
            continue
        base_seen = (lowest - s_bot) * _dot3(nu, dl) < params.base_gap_m
        if (lowest - s_bot) > params.max_base_gap_m:
            out[i] = rejected(stem_id, "base_too_far")  # a guess that long is not a cut point
            sec_in.append(None)
            continue
        if base_seen:
            # The mask shows where the spear enters the soil: the ray through its bottom-end centre
            # meets the soil at the stem's front; the axis is one radius further back. Laterally this
            # is far better than extending a 3D line fitted to noisy depth.
            s_end = float(s_px[i_end])
            # The centreline near the end, from the full bins next to it (the end bin itself is cut
            # obliquely by the soil line and would pull the centre sideways). The end pixel is in the
            # first or the last bin, so its neighbours are the next filled bins on one side.
            filled_bins = cnt.nonzero()[0]
            near_end = filled_bins[1:7] if top_up else filled_bins[::-1][1:7]
            if len(near_end) >= 3:
                slope, icpt = _linefit_small([smin + (j + 0.5) * params.bin_px for j in near_end.tolist()],
                                             tc[near_end].tolist())
                t_end = slope * s_end + icpt
            else:
                t_end = float(tc[b[i_end]])
            bx, by = normalized_ray(cu + s_end * ex + t_end * n2x, cv + s_end * ey + t_end * n2y, intr)
            ray_b = (bx, by, 1.0)
            den = _dot3(nu, ray_b)
            if abs(den) > 1e-6:
                hit = [x * (-pd_l / den) for x in ray_b]
                rbn = math.sqrt(bx * bx + by * by + 1.0)
                horiz = [x / rbn for x in ray_b]
                hn = _dot3(horiz, nu)
                horiz = [horiz[j] - hn * nu[j] for j in range(3)]
                a, e = gk.bounds[i], gk.bounds[i + 1]
                sa, ra = s_ax[a:e], r[a:e]
                r3 = sorted(ra[np.argpartition(sa, 2)[:3]].tolist() if e - a > 3 else ra.tolist())
                r0 = 0.5 * (r3[(len(r3) - 1) // 2] + r3[len(r3) // 2])
                hl = max(math.sqrt(_dot3(horiz, horiz)), 1e-9)
                cand = [hit[j] + r0 * horiz[j] / hl for j in range(3)]
                if math.dist(cand, bottom) < params.base_ray_agreement_m:  # agrees with the 3D line: take it
                    bottom = cand
                    s_bot = _dot3([bottom[j] - cl[j] for j in range(3)], dl)
        top = [cl[j] + s_top * dl[j] for j in range(3)]
        # The modelled apex must reproject onto the mask's far end; if not, the fit went wrong.
        span = float(s_px[i_max]) - smin
        if math.hypot(top[0] / top[2] * intr.fx + intr.ppx - uf, top[1] / top[2] * intr.fy + intr.ppy - vf) \
                > max(8.0, 0.1 * span):
            out[i] = rejected(stem_id, "inconsistent_top")
            sec_in.append(None)
            continue
        sec_in.append((s_bot, s_top, bottom, top, pd_l, base_seen, max(lowest - s_bot, 0.0)))

    # Sections: N = 4, 5, ... for every spear still above epsilon (or the fixed N).
    todo = [i for i in range(G) if sec_in[i] is not None]
    best: list = [None] * G
    s_bots = [x[0] if x else 0.0 for x in sec_in]
    s_tops = [x[1] if x else 0.0 for x in sec_in]
    for n in ([n_sections] if n_sections else range(params.min_sections, params.max_sections + 1)):
        if not todo:
            break
        res = _sections(A, s_ax, r, gk, todo, s_bots, s_tops, n, centre, dirs)
        nxt = []
        for i, (cen, dr, rad, rmse, edges) in zip(todo, res):
            fin = [x for x in rmse if x == x]
            max_rmse = max(fin) if fin else float("nan")
            best[i] = (n, cen, dr, rad, rmse, edges, max_rmse, fin)
            if max_rmse >= params.epsilon_m:  # nan (too few points per section) stops too
                nxt.append(i)
        todo = nxt
    # The stem's taper: a line r(s) through all its bins below the head, refitted twice without
    # the bins more than 10 % under it (occluders only ever narrow a bin). A section with no width
    # of its own (a hidden base) or one narrower than 80 % of the taper (an occluder over most of
    # it) takes the taper's value at its middle.
    alive = [i for i in range(G) if best[i] is not None]
    body_thr = [s_bots[i] + 0.85 * (s_tops[i] - s_bots[i]) if best[i] is not None else -math.inf for i in range(G)]
    body = s_ax < gk.spread(body_thr)
    n_body = [int(np.count_nonzero(body))] if G == 1 else np.bincount(gk.ids[body], minlength=G).tolist()
    fits: list = [None] * G
    fit_set = [i for i in alive if n_body[i] >= 4]
    if fit_set:
        L = len(s_ax)
        terms = np.empty((L, 5))
        terms[:, 0] = 1.0
        terms[:, 1], terms[:, 2] = s_ax, r
        np.multiply(s_ax, s_ax, out=terms[:, 3])
        np.multiply(s_ax, r, out=terms[:, 4])
        sel = body
        active = list(fit_set)
        for _ in range(3):
            if G == 1:
                sums = [blas1.vecmat(sel.astype(np.float64), terms).tolist()]
            else:
                sums = blas1.matmul(gk.onehot * sel, terms).tolist()
            line_a, line_b = [0.0] * G, [0.0] * G
            for i in active:
                c, sx, sy, sxx, sxy = sums[i]
                xm, ym = sx / c, sy / c
                vxx = sxx - sx * xm
                slope = (sxy - sx * ym) / vxx if vxx > 1e-12 * sxx else 0.0
                fits[i] = (slope, ym - slope * xm)
                line_a[i], line_b[i] = slope, ym - slope * xm
            new = body & (r >= 0.9 * (gk.spread(line_b) + gk.spread(line_a) * s_ax))
            n_sel = [int(np.count_nonzero(new))] if G == 1 else np.bincount(gk.ids[new], minlength=G).tolist()
            still = [i for i in active if n_sel[i] >= 4]
            if len(still) == len(active) == G:
                sel = new
            else:
                upd = np.zeros(G, bool)
                upd[active] = True
                sel = np.where(upd[gk.ids], new, sel) if G > 1 else (new if upd[0] else sel)
            active = still
            if not active:
                break
    for i in alive:
        stem_id = items[i][0]
        n, cen, dirs_s, rad, rmse, edges, max_rmse, fin = best[i]
        s_bot, s_top, bottom, top, pd_l, base_seen, gap = sec_in[i]
        # Sections with no visible bins (hidden base) take the radius of the nearest one that has.
        have = [math.isfinite(x) for x in rad]
        if not any(have):
            out[i] = rejected(stem_id, "no_width")
            continue
        if fits[i] is not None:
            slope, icpt = fits[i]
            rh = [x for x, h in zip(rad, have) if h]
            lo_r, hi_r = 0.5 * min(rh), 1.5 * max(rh)
            taper = [min(max(icpt + slope * (0.5 * (edges[j] + edges[j + 1])), lo_r), hi_r) for j in range(n)]
            rad = [t if (not h or x < 0.8 * t) else x for x, t, h in zip(rad, taper, have)]
        else:
            idx_have = [j for j in range(n) if have[j]]
            rad = [rad[min(idx_have, key=lambda q: abs(j - q))] for j in range(n)]
        poly = [bottom, *cen, top]
        length = sum(math.dist(poly[j], poly[j + 1]) for j in range(n + 1))
        sec_len = length / n
        sections = tuple(Section(center_m=tuple(cen[j]), radius_m=rad[j], length_m=sec_len, axis=tuple(dirs_s[j]),
                                 rmse_m=rmse[j] if math.isfinite(rmse[j]) else 0.0) for j in range(n))
        cut, seg_k = _walk_to_height(poly, nu, pd_l, params.cut_height_m)
        sec_k = min(max(seg_k - 1, 0), n - 1)
        axis_dir = dirs_s[sec_k]
        cn = math.sqrt(_dot3(cut, cut))
        view = [x / cn for x in cut]
        va = _dot3(view, axis_dir)
        approach = [view[j] - va * axis_dir[j] for j in range(3)]
        an = math.sqrt(_dot3(approach, approach))
        approach = [x / an for x in approach]
        fit_rms = sum(fin) / len(fin) if fin else 0.0
        uncertainty = math.sqrt(fit_rms * fit_rms + (0.03 * gap) * (0.03 * gap) + 0.001 * 0.001)
        out[i] = StemModel(stem_id=stem_id, status="ok", top_m=tuple(top), bottom_m=tuple(bottom),
                           base_seen=bool(base_seen), sections=sections, max_rmse_m=max_rmse, length_m=length,
                           cut_point_m=tuple(cut), approach=tuple(approach),
                           cut_radius_m=rad[sec_k], cut_uncertainty_m=uncertainty, base_gap_m=float(gap),
                           tip_seen=items[i][16] is None)
    return out

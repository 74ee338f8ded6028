"""Exact ray casting of capsule chains, vectorized over (segment, pixel) pairs.

Every thin thing in the scene (spears, weed blades, steel rods, fern stems, drip hose) is a chain
of capsules: a segment A-B swept by a sphere of radius r. A capsule has a closed-form ray
intersection, so the depth of every rendered surface point is exact (no mesh facets), and a
surface point lies exactly at distance r from its segment: the truth polyline *is* the geometry.

Rendering one view: each segment's screen bounding box gives the (segment, pixel) pairs to test;
all pairs are intersected in one vectorized call and reduced to a z-buffer with `np.minimum.at`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Capsules:
    """S capsule segments. `obj` indexes the owning object; `s0` is the arc length at `a`."""

    a: np.ndarray  # (S,3)
    b: np.ndarray  # (S,3)
    r: np.ndarray  # (S,)
    obj: np.ndarray  # (S,) int
    s0: np.ndarray  # (S,) arc length of `a` along the owning object's axis (m), may be < 0
    length: np.ndarray  # (S,) |b - a|

    @staticmethod
    def concat(parts: list[Capsules]) -> Capsules:
        if not parts:
            z3 = np.zeros((0, 3))
            return Capsules(z3, z3, np.zeros(0), np.zeros(0, int), np.zeros(0), np.zeros(0))
        return Capsules(*(np.concatenate([getattr(p, k) for p in parts])
                          for k in ("a", "b", "r", "obj", "s0", "length")))

    def transformed(self, rot: np.ndarray, offset: np.ndarray) -> Capsules:
        """Apply p -> rot @ p + offset to the end points."""
        return Capsules(self.a @ rot.T + offset, self.b @ rot.T + offset, self.r, self.obj, self.s0,
                        self.length)

    def __len__(self) -> int:
        return len(self.r)


def chain(points: np.ndarray, radii: np.ndarray, obj: int, s_start: float = 0.0) -> Capsules:
    """Capsules along a polyline of N points with N-1 segment radii."""
    points = np.asarray(points, float)
    a, b = points[:-1], points[1:]
    seg = np.linalg.norm(b - a, axis=1)
    s0 = s_start + np.concatenate([[0.0], np.cumsum(seg)[:-1]])
    return Capsules(a, b, np.asarray(radii, float), np.full(len(a), obj, int), s0, seg)


def intersect(o: np.ndarray, d: np.ndarray, a: np.ndarray, b: np.ndarray, r: np.ndarray,
              graze: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """First hit of rays o + t d with capsules (a, b, r), all arrays broadcast over N.

    Returns (t, w): ray parameter (inf where missed; d need not be unit, so with z-normalized
    camera rays t is the z depth) and w in [0, 1], the hit's position along a-b. With `graze` > 0,
    rays that miss by a relative discriminant under `graze` count as (tangent) hits: a float32 pass
    uses this so that no hit is lost to rounding, and float64 then decides.
    """
    o = np.broadcast_to(o, a.shape)
    d = np.broadcast_to(d, a.shape)
    ba = b - a
    oa = o - a
    bb = np.einsum("ij,ij->i", ba, ba)
    bd = np.einsum("ij,ij->i", ba, d)
    bo = np.einsum("ij,ij->i", ba, oa)
    dd = np.einsum("ij,ij->i", d, d)
    od = np.einsum("ij,ij->i", oa, d)
    oo = np.einsum("ij,ij->i", oa, oa)
    r2 = r * r
    # Infinite cylinder around a-b: qa t^2 + 2 qb t + qc = 0.
    qa = bb * dd - bd * bd
    qb = bb * od - bo * bd
    qc = bb * oo - bo * bo - r2 * bb
    disc = qb * qb - qa * qc
    t = np.full(len(bb), np.inf, dtype=bb.dtype)
    hit = disc >= (-graze * qb * qb if graze else 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_body = (-qb - np.sqrt(np.where(hit, np.maximum(disc, 0.0), 0.0))) / qa
    y = bo + t_body * bd  # projection of the hit on a-b, times |ba|
    body = hit & (qa > 1e-12 * bb * dd) & (y > 0.0) & (y < bb)
    t[body] = t_body[body]
    # Otherwise the end sphere on the side the cylinder hit fell (or, for rays along the axis,
    # the nearer one).
    cap = hit & ~body
    if cap.any():
        idx = np.nonzero(cap)[0]
        use_b = (y[idx] >= bb[idx]) | ((~np.isfinite(y[idx])) & (bd[idx] < 0))
        centre = np.where(use_b[:, None], b[idx], a[idx])
        oc = o[idx] - centre
        di = d[idx]
        sb = np.einsum("ij,ij->i", oc, di)
        sdd = dd[idx]
        sc = np.einsum("ij,ij->i", oc, oc) - r2[idx]
        sdisc = sb * sb - sdd * sc
        ok = sdisc >= (-graze * sb * sb if graze else 0.0)
        ts = (-sb - np.sqrt(np.where(ok, np.maximum(sdisc, 0.0), 0.0))) / sdd
        t[idx[ok]] = ts[ok]
    t[t <= 0.0] = np.inf  # behind the ray origin (or origin inside the capsule)
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.clip((bo + t * bd) / bb, 0.0, 1.0)
    return t, w


def pairs_in_boxes(u0: np.ndarray, u1: np.ndarray, v0: np.ndarray, v1: np.ndarray, width: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All (segment, u, v) pairs with u0<=u<=u1, v0<=v<=v1 per segment (boxes already clipped)."""
    w = np.maximum(u1 - u0 + 1, 0)
    h = np.maximum(v1 - v0 + 1, 0)
    n = w * h
    total = int(n.sum())
    seg = np.repeat(np.arange(len(n)), n)
    start = np.repeat(np.cumsum(n) - n, n)
    local = np.arange(total) - start
    ww = w[seg]
    u = u0[seg] + local % ww
    v = v0[seg] + local // ww
    return seg, u, v


def zbuffer(t: np.ndarray, pix: np.ndarray, npix: int) -> tuple[np.ndarray, np.ndarray]:
    """Nearest t per pixel (inf where nothing, float64) and the index of the pair that won (-1
    where none)."""
    zbuf = np.full(npix, np.inf, dtype=t.dtype)
    finite = np.isfinite(t)
    np.minimum.at(zbuf, pix[finite], t[finite])
    win = np.full(npix, -1, np.int64)
    sel = np.nonzero(finite & (t <= zbuf[pix]))[0]
    win[pix[sel]] = sel
    return zbuf.astype(np.float64), win


@dataclass
class CastResult:
    """Per-pixel nearest capsule hit of one view (flattened pixel index)."""

    t: np.ndarray  # (P,) nearest t, inf where no capsule
    seg: np.ndarray  # (P,) winning segment, -1 where none
    w: np.ndarray  # (P,) position along the winning segment
    pair_seg: np.ndarray  # every hitting pair: segment
    pair_pix: np.ndarray  # every hitting pair: pixel
    pair_w: np.ndarray  # every hitting pair: position along segment


def cast_perspective(caps: Capsules, fx: float, fy: float, ppx: float, ppy: float, width: int,
                     height: int, near: float = 0.02) -> CastResult:
    """Render capsules (camera frame, optical axes) through a pinhole camera of z-normalized rays."""
    npix = width * height
    keep = (caps.a[:, 2] > near) | (caps.b[:, 2] > near)
    idx = np.nonzero(keep)[0]
    if len(idx) == 0:
        return _empty(npix)
    a, b, r = caps.a[idx], caps.b[idx], caps.r[idx]
    za = np.maximum(a[:, 2], near)
    zb = np.maximum(b[:, 2], near)
    ua, va = a[:, 0] / za * fx + ppx, a[:, 1] / za * fy + ppy
    ub, vb = b[:, 0] / zb * fx + ppx, b[:, 1] / zb * fy + ppy
    # A sphere of radius r at depth z projects to an ellipse a little wider than r f / z when
    # off-axis; 1.15x plus 0.75 px covers it over this field of view (a test checks it).
    m = 1.15 * r * max(fx, fy) / np.minimum(za, zb) + 0.75
    u0 = np.clip(np.floor(np.minimum(ua, ub) - m), 0, width - 1).astype(np.int64)
    u1 = np.clip(np.ceil(np.maximum(ua, ub) + m), -1, width - 1).astype(np.int64)
    v0 = np.clip(np.floor(np.minimum(va, vb) - m), 0, height - 1).astype(np.int64)
    v1 = np.clip(np.ceil(np.maximum(va, vb) + m), -1, height - 1).astype(np.int64)
    offscreen = (np.maximum(ua, ub) + m < 0) | (np.minimum(ua, ub) - m > width - 1) | \
        (np.maximum(va, vb) + m < 0) | (np.minimum(va, vb) - m > height - 1)
    u1[offscreen] = u0[offscreen] - 1
    lseg, u, v = pairs_in_boxes(u0, u1, v0, v1, width)
    near_seg = _near_segment(u, v, lseg, ua, va, ub, vb, m)
    lseg, u, v = lseg[near_seg], u[near_seg], v[near_seg]
    f32 = np.float32

    def rays(sel, dtype):
        return np.stack([(u[sel] - ppx) / fx, (v[sel] - ppy) / fy, np.ones(len(sel))], axis=1).astype(dtype)

    # Which capsule is nearest is decided in float32; the winners' depth is then recomputed in
    # float64, so the rendered depth is exact to well under a micrometre.
    allp = np.arange(len(u))
    t, w = intersect(np.zeros((1, 3), f32), rays(allp, f32), a[lseg].astype(f32), b[lseg].astype(f32),
                     r[lseg].astype(f32), graze=1e-4)

    def refine(sel):
        return intersect(np.zeros((1, 3)), rays(sel, np.float64), a[lseg[sel]], b[lseg[sel]], r[lseg[sel]])

    return _reduce(t, w, idx[lseg], v * width + u, npix, refine)


def cast_orthographic(caps: Capsules, origin: np.ndarray, e1: np.ndarray, e2: np.ndarray,
                      direction: np.ndarray, texel: float, width: int, height: int) -> CastResult:
    """Render capsules with parallel rays: texel (i, j) starts at origin + (i e1 + j e2) texel."""
    npix = width * height
    rel_a, rel_b = caps.a - origin, caps.b - origin
    ia, ja = rel_a @ e1 / texel, rel_a @ e2 / texel
    ib, jb = rel_b @ e1 / texel, rel_b @ e2 / texel
    m = caps.r / texel + 1.5
    u0 = np.clip(np.floor(np.minimum(ia, ib) - m), 0, width - 1).astype(np.int64)
    u1 = np.clip(np.ceil(np.maximum(ia, ib) + m), -1, width - 1).astype(np.int64)
    v0 = np.clip(np.floor(np.minimum(ja, jb) - m), 0, height - 1).astype(np.int64)
    v1 = np.clip(np.ceil(np.maximum(ja, jb) + m), -1, height - 1).astype(np.int64)
    off = (np.maximum(ia, ib) + m < 0) | (np.minimum(ia, ib) - m > width - 1) | \
        (np.maximum(ja, jb) + m < 0) | (np.minimum(ja, jb) - m > height - 1)
    u1[off] = u0[off] - 1
    seg, u, v = pairs_in_boxes(u0, u1, v0, v1, width)
    near_seg = _near_segment(u, v, seg, ia, ja, ib, jb, m)
    seg, u, v = seg[near_seg], u[near_seg], v[near_seg]
    f32 = np.float32
    o = (origin + (u[:, None] * texel) * e1 + (v[:, None] * texel) * e2).astype(f32)
    t, w = intersect(o, direction[None, :].astype(f32), caps.a[seg].astype(f32), caps.b[seg].astype(f32),
                     caps.r[seg].astype(f32))
    return _reduce(t, w, seg, v * width + u, npix)


def _near_segment(u, v, seg, ua, va, ub, vb, margin) -> np.ndarray:
    """Pairs whose pixel lies within `margin` of the segment's 2D projection: a cheap float32
    test that drops most of a box's pixels before the exact 3D intersection."""
    f = np.float32
    pa_u, pa_v = ua.astype(f)[seg], va.astype(f)[seg]
    du, dv = (ub - ua).astype(f)[seg], (vb - va).astype(f)[seg]
    ru, rv = u.astype(f) - pa_u, v.astype(f) - pa_v
    ll = du * du + dv * dv + f(1e-6)
    k = np.clip((ru * du + rv * dv) / ll, f(0.0), f(1.0))
    eu, ev = ru - k * du, rv - k * dv
    mm = margin.astype(f)[seg]
    return eu * eu + ev * ev <= mm * mm


def _reduce(t, w, seg, pix, npix, refine=None) -> CastResult:
    zb, win = zbuffer(t, pix, npix)
    has = np.flatnonzero(win >= 0)
    out_seg = np.full(npix, -1, np.int64)
    out_w = np.zeros(npix)
    out_seg[has] = seg[win[has]]
    out_w[has] = w[win[has]]
    if refine is not None and len(has):
        t64, w64 = refine(win[has])
        zb[has] = t64
        out_w[has] = w64
        # A float32 winner that float64 calls a miss grazed a silhouette: that pixel's pairs are
        # all redone in float64 (a handful of pixels per frame).
        lost = has[~np.isfinite(t64)]
        if len(lost):
            mark = np.zeros(npix, bool)
            mark[lost] = True
            cand = np.flatnonzero(mark[pix])
            tc, wc = refine(cand)
            zl, wl = zbuffer(tc, pix[cand], npix)
            zb[lost] = zl[lost]
            found = lost[wl[lost] >= 0]
            out_seg[lost] = -1
            out_seg[found] = seg[cand[wl[found]]]
            out_w[found] = wc[wl[found]]
    hit = np.isfinite(t)
    return CastResult(zb, out_seg, out_w, seg[hit], pix[hit], w[hit])


def _empty(npix: int) -> CastResult:
    e = np.zeros(0, np.int64)
    return CastResult(np.full(npix, np.inf), np.full(npix, -1, np.int64), np.zeros(npix), e, e,
                      np.zeros(0))


def split_long(caps: Capsules, max_len: float) -> tuple[Capsules, np.ndarray, np.ndarray, np.ndarray]:
    """Cut segments longer than `max_len` into equal pieces so their screen boxes stay tight.

    Returns the pieces and, per piece, the parent segment index and the affine map w -> w0 + k w
    from a piece's position to its parent's.
    """
    k = np.maximum(np.ceil(caps.length / max_len).astype(np.int64), 1)
    parent = np.repeat(np.arange(len(k)), k)
    j = np.arange(len(parent)) - np.repeat(np.cumsum(k) - k, k)
    kk = k[parent].astype(float)
    w0, w1 = j / kk, (j + 1) / kk
    d = caps.b[parent] - caps.a[parent]
    pieces = Capsules(caps.a[parent] + w0[:, None] * d, caps.a[parent] + w1[:, None] * d, caps.r[parent],
                      caps.obj[parent], caps.s0[parent] + w0 * caps.length[parent],
                      caps.length[parent] / kk)
    return pieces, parent, w0, 1.0 / kk

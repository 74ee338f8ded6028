"""The capsule ray caster against a brute-force reference."""

import numpy as np
import pytest

from ys3am_edge.sim.raycast import Capsules, cast_perspective, chain, intersect, split_long


def _march_reference(o, d, a, b, r):
    """First t where the ray enters the capsule, by dense sampling then bisection."""
    ts = np.linspace(0, 2.0, 20001)
    p = o + ts[:, None] * d
    ba = b - a
    k = np.clip(((p - a) @ ba) / (ba @ ba), 0, 1)
    sd = np.linalg.norm(p - a - k[:, None] * ba, axis=1) - r
    inside = np.nonzero(sd <= 0)[0]
    if len(inside) == 0:
        return np.inf
    lo, hi = ts[max(inside[0] - 1, 0)], ts[inside[0]]
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        q = o + mid * d
        kk = np.clip(((q - a) @ ba) / (ba @ ba), 0, 1)
        if np.linalg.norm(q - a - kk * ba) - r <= 0:
            hi = mid
        else:
            lo = mid
    return hi


def test_intersect_matches_brute_force():
    rng = np.random.default_rng(0)
    n = 300
    a = rng.uniform(-0.05, 0.05, (n, 3)) + [0, 0, 0.5]
    b = a + rng.normal(0, 0.03, (n, 3))
    r = rng.uniform(0.002, 0.01, n)
    # Aim rays near each capsule so that many hit, some graze, some miss.
    target = a + rng.uniform(0, 1, (n, 1)) * (b - a) + rng.normal(0, 0.008, (n, 3))
    d = target / target[:, 2:3]
    o = np.zeros((n, 3))
    t, w = intersect(o, d, a, b, r)
    hits = 0
    for i in range(n):
        ref = _march_reference(o[i], d[i], a[i], b[i], r[i])
        if np.isinf(ref):
            assert np.isinf(t[i]) or abs(t[i] - ref) < 1e-3
            continue
        hits += 1
        assert abs(t[i] - ref) < 2e-5, (i, t[i], ref)
        p = t[i] * d[i]
        q = a[i] + w[i] * (b[i] - a[i])
        assert abs(np.linalg.norm(p - q) - r[i]) < 2e-5
    assert hits > 100


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_screen_box_culling_loses_no_pixel(seed):
    """The per-segment screen box (with its margin) and the 2D prefilter keep every hit that an
    exhaustive test over all pixels finds."""
    rng = np.random.default_rng(seed)
    parts = []
    for k in range(12):
        p0 = rng.uniform([-0.2, -0.15, 0.25], [0.2, 0.15, 0.7])
        pts = p0 + np.cumsum(rng.normal(0, 0.03, (4, 3)), axis=0)
        parts.append(chain(np.vstack([p0, pts]), rng.uniform(0.001, 0.012, 4), k))
    caps = Capsules.concat(parts)
    W, H, fx, fy, ppx, ppy = 160, 120, 150.0, 150.0, 80.0, 60.0
    res = cast_perspective(caps, fx, fy, ppx, ppy, W, H)
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    d = np.stack([(uu.ravel() - ppx) / fx, (vv.ravel() - ppy) / fy, np.ones(W * H)], axis=1)
    best = np.full(W * H, np.inf)
    for s in range(len(caps)):
        t, _ = intersect(np.zeros((1, 3)), d, np.repeat(caps.a[s:s + 1], W * H, 0),
                         np.repeat(caps.b[s:s + 1], W * H, 0), np.repeat(caps.r[s:s + 1], W * H))
        best = np.minimum(best, t)
    hit = np.isfinite(best)
    assert hit.sum() > 500
    assert np.array_equal(np.isfinite(res.t), hit)
    # The nearest capsule is chosen in float32: a near-tie may pick one a few micrometres behind.
    assert np.allclose(res.t[hit], best[hit], atol=1e-5)


def test_split_long_keeps_geometry():
    caps = chain(np.array([[0, 0, 0.5], [0.1, 0, 0.5], [0.1, 0.01, 0.5]]), np.array([0.003, 0.002]), 0)
    pieces, parent, w0, ws = split_long(caps, 0.03)
    assert len(pieces) == 4 + 1
    assert np.allclose(pieces.length.sum(), caps.length.sum())
    # A piece's w maps back onto its parent.
    k = 2
    p_piece = pieces.a[k] + 0.5 * (pieces.b[k] - pieces.a[k])
    par = parent[k]
    p_parent = caps.a[par] + (w0[k] + 0.5 * ws[k]) * (caps.b[par] - caps.a[par])
    assert np.allclose(p_piece, p_parent)

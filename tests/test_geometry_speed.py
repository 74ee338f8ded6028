"""The fast geometry paths (issue 13) against the plain computations they replace, and the soil
tracker's reuse decisions. Timing goals are measured by `ys3am-edge bench geometry`, not here."""

import cv2
import numpy as np
import pytest

from ys3am_edge.geometry import stem
from ys3am_edge.geometry.completion import complete_at, complete_depth
from ys3am_edge.geometry.deproject import deproject, normalized_ray, normalized_rays
from ys3am_edge.geometry.frame import SoilTracker, fit_soil, model_frame, near_spears, soil_points, spear_pixels
from ys3am_edge.geometry.soil import fit_plane, fit_soil_plane
from ys3am_edge.geometry.stem import GeometryParams, model_stem_pixels, model_stems_pixels
from ys3am_edge.types import Intrinsics


def _depth(f):
    return f.depth.astype(np.float32) * np.float32(0.001)


def _vec(s):
    """Every number of a stem model, for exact comparisons."""
    return np.array([*s.top_m, *s.bottom_m, *s.cut_point_m, *s.approach, s.length_m, s.cut_radius_m,
                     s.max_rmse_m, s.cut_uncertainty_m, s.base_gap_m,
                     *[x for c in s.sections for x in (*c.center_m, c.radius_m, c.length_m, *c.axis, c.rmse_m)]])


def test_closed_form_eigenvectors_match_lapack():
    rng = np.random.default_rng(0)
    for _ in range(2000):
        a, c = rng.uniform(0, 10, 2) ** 3
        b = rng.normal() * rng.uniform(0, 10) ** 3
        w, v = np.linalg.eigh(np.array([[a, b], [b, c]]))
        x, y = stem._minor_axis_2d(a, b, c)
        if w[1] - w[0] > 1e-6 * w[1]:
            # same vector and the same orientation as np.linalg.eigh (the bins start at the same end)
            assert np.allclose([x, y], v[:, 0], atol=1e-9)
        q = rng.normal(size=(rng.integers(3, 60), 3)) * rng.uniform(0.001, 0.2, 3)
        C = q.T @ q
        w, v = np.linalg.eigh(C)
        got = stem._top_eigen(*C[0], C[1, 1], C[1, 2], C[2, 2])
        if w[2] - w[1] > 1e-3 * w[2]:
            assert got is not None
            assert abs(abs(np.dot(got[0], v[:, 2])) - 1.0) < 1e-9 and abs(got[1] - w[2]) < 1e-9 * w[2]
    # a repeated largest eigenvalue has no unique axis: the caller falls back to eigh
    assert stem._top_eigen(1.0, 0.0, 0.0, 1.0, 0.0, 1.0) is None
    assert stem._top_eigen(0.0, 0.0, 0.0, 0.0, 0.0, 0.0) is None


def test_scalar_ray_matches_the_vectorized_one():
    for model, coeffs in (("none", (0, 0, 0, 0, 0)), ("inverse_brown_conrady", (0.12, -0.05, 0.001, 0.002, 0.01)),
                          ("brown_conrady", (-0.06, 0.07, -0.0015, 0.0008, -0.02))):
        intr = Intrinsics(640, 480, 615.9, 616.1, 320.5, 243.1, model, coeffs)
        for u, v in ((0.0, 0.0), (320.5, 243.1), (639.0, 479.0), (100.25, 400.75)):
            x, y = normalized_rays(np.array([u]), np.array([v]), intr)
            assert normalized_ray(u, v, intr) == (float(x[0]), float(y[0]))


def test_completion_on_the_bounding_box_equals_the_margin_roi():
    """complete_at (tight box, read at the mask pixels) gives the depth complete_depth gives on the
    6 px margin ROI, also for large sparse regions (later rounds dilate only around the holes)."""
    rng = np.random.default_rng(1)
    for trial in range(40):
        H, W = (int(x) for x in rng.integers(20, 160, 2))
        mask = np.zeros((H, W), np.uint8)
        p0, p1 = rng.integers(0, [W, H]), rng.integers(0, [W, H])
        cv2.line(mask, tuple(int(x) for x in p0), tuple(int(x) for x in p1), 1, int(rng.integers(2, 14)))
        if trial % 3 == 0:
            cv2.circle(mask, (W // 2, H // 2), int(rng.integers(2, 30)), 1, -1)
        depth = rng.uniform(0.2, 2.4, (H, W)).astype(np.float32)
        depth[rng.random((H, W)) < rng.uniform(0, 0.9)] = 0
        if trial % 4 == 0:
            depth[H // 3:2 * H // 3] = 0  # a shadow band: several rounds of filling
        vs, us = np.nonzero(mask)
        if not len(us):
            continue
        pad = np.zeros((H + 12, W + 12), bool)
        pad[6:-6, 6:-6] = mask.astype(bool)
        dpad = np.zeros((H + 12, W + 12), np.float32)
        dpad[6:-6, 6:-6] = depth
        ref, n_ref = complete_depth(dpad, pad)
        x0, x1, y0, y1 = us.min(), us.max() + 1, vs.min(), vs.max() + 1
        flat = (vs - y0) * (x1 - x0) + (us - x0)
        roi = np.zeros((y1 - y0, x1 - x0), np.uint8)
        roi.ravel()[flat] = 1
        z, n_seed = complete_at(depth[y0:y1, x0:x1], roi, flat)
        assert n_seed == n_ref
        assert np.array_equal(z, ref[vs + 6, us + 6] if n_ref else np.zeros(len(us)))


def test_spear_pixels_groups_like_nonzero(frames):
    for f in frames[:3]:
        for labels in (f.labels, f.labels.astype(np.int64), f.labels.astype(np.uint8)):
            vs, us = np.nonzero(labels)
            lab = labels[vs, us]
            ref = [(int(k), us[lab == k], vs[lab == k]) for k in np.unique(lab)]
            got = spear_pixels(labels)
            assert [g[0] for g in got] == [r[0] for r in ref]
            for (_, gu, gv), (_, ru, rv) in zip(got, ref):
                assert np.array_equal(gu, ru) and np.array_equal(gv, rv)
    assert spear_pixels(np.zeros((4, 5), np.uint16)) == []
    big = np.zeros((20, 20), np.uint16)
    big[2:5, 2:5], big[10:12, 3:9] = 300, 7  # large label values: no 1..max loop
    assert [k for k, _, _ in spear_pixels(big)] == [7, 300]


def test_batched_spears_equal_one_at_a_time(frames):
    """model_frame models a frame's spears together: the same models as one call per spear."""
    for f in frames[:4]:
        depth = _depth(f)
        soil = fit_soil(f.labels, depth, f.intrinsics)
        spears = spear_pixels(f.labels)
        together = model_stems_pixels(spears, depth, f.intrinsics, soil.plane, GeometryParams(), soil.local_points)
        for (k, us, vs), s in zip(spears, together):
            alone = model_stem_pixels(k, us, vs, depth, f.intrinsics, soil.plane, soil_points=soil.local_points)
            assert s.stem_id == alone.stem_id == k and s.status == alone.status
            if s.ok:
                assert s.n_sections == alone.n_sections
                assert np.allclose(_vec(s), _vec(alone), rtol=0, atol=1e-9, equal_nan=True)


def test_soil_points_and_near_spears_match_the_full_image_computation(frames):
    for f in frames[:3]:
        depth, intr = _depth(f), f.intrinsics
        away = cv2.dilate((f.labels > 0).astype(np.uint8), np.ones((15, 15), np.uint8)) == 0
        sub = np.zeros_like(away)
        sub[::6, ::6] = True
        v, u = np.nonzero(away & sub & (depth > 0) & (depth < 2.0))
        ref = deproject(u, v, depth[v, u], intr)
        pts = soil_points(depth, f.labels > 0, intr)
        assert np.array_equal(pts, ref)
        # near_spears: the distance table to the 40 anchor pixels, in float64
        v, u = np.nonzero((f.labels > 0) & (depth > 0))
        pick = np.linspace(0, len(u) - 1, min(len(u), 200)).astype(int)
        a = deproject(u[pick], v[pick], depth[v[pick], u[pick]], intr)[:: max(len(pick) // 40, 1)]
        d2 = ((ref[:, None, :] - a[None]) ** 2).sum(axis=2)
        near = (d2 < 0.25 ** 2).any(axis=1)
        assert np.array_equal(near_spears(pts, f.labels, depth, intr), ref[near])


def test_plane_refit_equals_svd():
    rng = np.random.default_rng(2)
    n = np.array([0.1, -0.6, -0.79])
    n /= np.linalg.norm(n)
    e1 = np.cross(n, [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    pts = rng.uniform(-0.4, 0.4, (3000, 1)) * e1 + rng.uniform(-0.3, 0.3, (3000, 1)) * e2
    pts = pts + np.array([0.0, 0.2, 0.6]) + rng.normal(0, 0.003, (3000, 1)) * n
    centre = pts.mean(axis=0)
    ref = np.linalg.svd(pts - centre, full_matrices=False)[2][-1]
    got = fit_plane(pts)
    assert abs(abs(got[:3] @ ref) - 1.0) < 1e-12 and abs(abs(got[3]) - abs(ref @ centre)) < 1e-12
    w = (rng.random(3000) < 0.5).astype(np.float64)
    sel = pts[w > 0]
    ref_w = np.linalg.svd(sel - sel.mean(axis=0), full_matrices=False)[2][-1]
    assert abs(abs(fit_plane(pts, w)[:3] @ ref_w) - 1.0) < 1e-12
    plane, rms = fit_soil_plane(pts)
    assert abs(abs(plane[:3] @ n) - 1.0) < 1e-4 and rms < 0.005


def test_local_soil_height_matches_brute_force():
    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(-0.5, 0.5, 4000), rng.uniform(-0.4, 0.4, 4000), rng.uniform(0.4, 0.6, 4000)])
    n_up = np.array([0.0, -0.5, -0.866])
    guesses = [[float(x), float(y), 0.5] for x, y in rng.uniform(-0.45, 0.45, (9, 2))] + [[3.0, 3.0, 0.5]]
    for arr in (pts, stem.order_soil_points(pts)):
        got = stem._local_soil(arr, guesses, 0.05, n_up, 0.2)
        for g, h in zip(guesses, got):
            d = np.linalg.norm(pts - g, axis=1) < 0.05
            assert (h is None) == (d.sum() < 20)
            if h is not None:
                assert abs(h - np.median(pts[d] @ n_up + 0.2)) < 1e-12
        assert stem._local_soil(arr, guesses[:1], 0.05, n_up, 0.2)[0] == got[0]


def test_soil_tracker_reuses_a_still_scene_and_refits_when_it_changes(frames):
    f0, f1 = frames[0], frames[3]
    d0 = _depth(f0)
    tracker = SoilTracker(max_age=4)
    first = tracker.fit(f0.labels, d0, f0.intrinsics)
    assert tracker.last_refit and first.plane is not None
    fitted = fit_soil(f0.labels, d0, f0.intrinsics)
    assert np.array_equal(first.plane, fitted.plane) and np.array_equal(first.local_points, fitted.local_points)
    # the same view again: the check passes, the plane is kept, the local points are this frame's
    again = tracker.fit(f0.labels, d0, f0.intrinsics)
    assert not tracker.last_refit and np.array_equal(again.plane, first.plane) and len(again.local_points)
    # the camera moved 3 cm back along its axis: the soil is further away, the old plane fails
    moved = np.where(d0 > 0, d0 + np.float32(0.03), 0).astype(np.float32)
    tracker.fit(f0.labels, moved, f0.intrinsics)
    assert tracker.last_refit
    # a new scene refits
    tracker.fit(f1.labels, _depth(f1), f1.intrinsics)
    assert tracker.last_refit
    # a still scene refits at the latest every max_age frames, and after reset()
    outcomes = [tracker.fit(f1.labels, _depth(f1), f1.intrinsics) and tracker.last_refit for _ in range(6)]
    assert outcomes == [False, False, False, True, False, False]
    tracker.reset()
    tracker.fit(f1.labels, _depth(f1), f1.intrinsics)
    assert tracker.last_refit and tracker.refits >= 5 and tracker.reuses >= 5
    # model_frame takes the tracker's soil as it takes fit_soil's
    geo = model_frame(f1.labels, _depth(f1), f1.intrinsics, soil=tracker.fit(f1.labels, _depth(f1), f1.intrinsics))
    assert any(s.ok for s in geo.stems)


def test_soil_tracker_without_soil_keeps_trying():
    intr = Intrinsics(160, 120, 150.0, 150.0, 80.0, 60.0)
    labels = np.zeros((120, 160), np.uint16)
    labels[30:90, 70:80] = 1
    depth = np.zeros((120, 160), np.float32)
    tracker = SoilTracker()
    for _ in range(3):
        soil = tracker.fit(labels, depth, intr)
        assert soil.plane is None and tracker.last_refit


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int32, np.int64])
def test_model_frame_label_dtypes(frames, dtype):
    f = frames[1]
    ref = model_frame(f.labels, _depth(f), f.intrinsics)
    got = model_frame(f.labels.astype(dtype), _depth(f), f.intrinsics)
    assert [s.status for s in got.stems] == [s.status for s in ref.stems]
    for a, b in zip(got.stems, ref.stems):
        if a.ok:
            assert np.array_equal(_vec(a), _vec(b), equal_nan=True)


def test_single_thread_products_equal_the_plain_ones():
    from ys3am_edge.geometry import single_thread as blas1

    rng = np.random.default_rng(4)
    a, b = rng.normal(size=(300, 4)), rng.normal(size=(4, 900))
    assert np.allclose(blas1.matmul(a, b), a @ b, rtol=0, atol=1e-12)
    c = rng.normal(size=(4, 9000))
    assert np.allclose(blas1.matmul_cols(a[:40], c), a[:40] @ c, rtol=0, atol=1e-12)
    p, w = rng.normal(size=(20000, 3)), rng.random(20000)
    assert np.allclose(blas1.matmul(p, w[:3]), p @ w[:3], rtol=0, atol=1e-12)
    assert np.allclose(blas1.vecmat(w, p), w @ p, rtol=1e-12)
    assert np.allclose(blas1.weighted_scatter(p, w), (p * w[:, None]).T @ p, rtol=1e-12)
    q = rng.normal(size=(2, 120000))
    assert np.allclose(blas1.gram(q), q @ q.T, rtol=1e-12)

"""The soil plane: RANSAC over depth outside the spear masks, then a least-squares refit.

The plane is [a, b, c, d] with a unit normal (a, b, c) pointing up out of the soil (towards the
camera side), a x + b y + c z + d = 0 in the camera frame.
"""

from __future__ import annotations

import numpy as np

from ys3am_edge.geometry import single_thread as blas1


def fit_plane(points: np.ndarray, weight: np.ndarray | None = None) -> np.ndarray:
    """Least-squares plane through points (N,3) (those with `weight` 1, if given): the normal is the
    scatter matrix's eigenvector of the smallest eigenvalue (a 3x3 eigen-solve instead of an N x 3
    SVD; the same plane for soil patches, whose thickness is far from the conditioning limit).
    Sums are products with a ones/weight vector: numpy's sum along axis 0 of an (N, 3) array is
    ~10x slower."""
    w = np.ones(len(points)) if weight is None else weight
    n_pts = float(w.sum())
    centre = blas1.vecmat(w, points) / n_pts
    scatter = blas1.weighted_scatter(points, w) - n_pts * np.outer(centre, centre)
    n = np.linalg.eigh(scatter)[1][:, 0]
    return np.array([*n, -float(n @ centre)])


fit_plane_svd = fit_plane  # the former name


def orient_up(plane: np.ndarray) -> np.ndarray:
    """Normal towards the camera (the camera looks down at the soil, so the origin is above it)."""
    return -plane if plane[3] < 0 else plane


def fit_soil_plane(points: np.ndarray, rng: np.random.Generator | None = None, iterations: int = 200,
                   inlier_m: float = 0.01, max_points: int = 20000) -> tuple[np.ndarray | None, float]:
    """Robust plane through soil points (N,3). Returns (plane, inlier RMS in m), (None, nan) if the
    points do not support one (fewer than 100, or under 30 % inliers)."""
    pts = np.asarray(points, np.float64)
    if len(pts) < 100:
        return None, float("nan")
    rng = rng or np.random.default_rng(0)
    if len(pts) > max_points:
        pts = pts[rng.choice(len(pts), max_points, replace=False)]
    idx = rng.integers(0, len(pts), (iterations, 3))
    p0, p1, p2 = pts[idx[:, 0]], pts[idx[:, 1]], pts[idx[:, 2]]
    a, b = p1 - p0, p2 - p0
    n = np.empty_like(a)  # a x b, row-wise (np.cross has a large fixed cost)
    n[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    n[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    n[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    norm = np.sqrt(np.einsum("ij,ij->i", n, n))
    ok = norm > 1e-9
    n, p0 = n[ok] / norm[ok, None], p0[ok]
    d = -np.einsum("ij,ij->i", n, p0)
    # Score all hypotheses at once on a subsample (800 points tell the best of 200 planes apart; float32
    # halves the cost of the 200 x 800 distance table, the refit below is float64 on every point).
    sub = np.ones((4, min(len(pts), 800)), np.float32)
    sub[:3] = pts[rng.choice(len(pts), sub.shape[1], replace=False)].T
    hyp = np.empty((len(n), 4), np.float32)
    hyp[:, :3], hyp[:, 3] = n, d
    dist = blas1.matmul(hyp, sub)
    np.abs(dist, out=dist)
    best = int(np.argmax(np.add.reduce((dist < inlier_m).view(np.uint8), axis=1, dtype=np.int32)))
    plane = np.array([*n[best], d[best]])
    prev = None
    for _ in range(3):  # refine on the inliers of the full set
        inl = np.abs(blas1.matmul(pts, plane[:3]) + plane[3]) < inlier_m
        if np.count_nonzero(inl) < 0.3 * len(pts):
            return None, float("nan")
        if prev is not None and np.array_equal(inl, prev):
            break  # the same inliers give the same plane again
        plane = fit_plane(pts, inl.astype(np.float64))
        prev = inl
    resid = (blas1.matmul(pts, plane[:3]) + plane[3])[inl]
    return orient_up(plane), float(np.sqrt(np.mean(resid ** 2)))

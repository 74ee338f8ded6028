"""The soil plane: RANSAC over depth outside the spear masks, then a least-squares refit.

The plane is [a, b, c, d] with a unit normal (a, b, c) pointing up out of the soil (towards the
camera side), a x + b y + c z + d = 0 in the camera frame.
"""

from __future__ import annotations

import numpy as np


def fit_plane_svd(points: np.ndarray) -> np.ndarray:
    centre = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - centre, full_matrices=False)
    n = vt[-1]
    return np.array([*n, -float(n @ centre)])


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
    n = np.cross(p1 - p0, p2 - p0)
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-9
    n, p0 = n[ok] / norm[ok, None], p0[ok]
    d = -np.einsum("ij,ij->i", n, p0)
    # Score all hypotheses at once on a subsample (800 points tell the best of 200 planes apart; float32
    # halves the cost of the 800 x 200 distance table, the refit below is float64 on every point).
    sub = pts[rng.choice(len(pts), min(len(pts), 800), replace=False)].astype(np.float32)
    dist = np.abs(sub @ n.T.astype(np.float32) + d[None, :].astype(np.float32))
    best = int(np.argmax((dist < inlier_m).sum(axis=0)))
    plane = np.array([*n[best], d[best]])
    for _ in range(3):  # refine on the inliers of the full set
        inl = np.abs(pts @ plane[:3] + plane[3]) < inlier_m
        if inl.sum() < 0.3 * len(pts):
            return None, float("nan")
        plane = fit_plane_svd(pts[inl])
    resid = pts[inl] @ plane[:3] + plane[3]
    return orient_up(plane), float(np.sqrt(np.mean(resid ** 2)))

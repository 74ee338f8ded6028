"""Pixel + depth -> 3D point for the RealSense distortion models, vectorized over pixel arrays.

Matches `pyrealsense2.rs2_deproject_pixel_to_point` (a test checks agreement to 1e-6 m):
- none: pinhole;
- inverse_brown_conrady (what the D435i color sensor reports): the image is undistorted by ten
  fixed-point iterations of the Brown-Conrady model, tangential terms on the distorted estimate;
- brown_conrady: the same iteration with the tangential terms on the current estimate.
`modified_brown_conrady` describes a forward-distorted image that RealSense itself cannot
deproject; asking for it raises ValueError.
"""

from __future__ import annotations

import numpy as np

from ys3am_edge.types import Intrinsics

ITERATIONS = 10


def _undistort(x0, y0, intr: Intrinsics):
    """Normalised distorted (x0, y0) to the ray's (x, y): numpy arrays or Python floats alike (the
    same arithmetic step for step; numpy's per-call cost dominates on scalars)."""
    model = intr.model
    if model == "none" or not any(intr.coeffs):
        return x0, y0
    k1, k2, p1, p2, k3 = intr.coeffs
    x, y = x0, y0  # rebound below, never written in place
    if model == "inverse_brown_conrady":
        for _ in range(ITERATIONS):
            r2 = x * x + y * y
            icdist = 1.0 / (1.0 + ((k3 * r2 + k2) * r2 + k1) * r2)
            xq, yq = x / icdist, y / icdist
            dx = 2 * p1 * xq * yq + p2 * (r2 + 2 * xq * xq)
            dy = 2 * p2 * xq * yq + p1 * (r2 + 2 * yq * yq)
            x, y = (x0 - dx) * icdist, (y0 - dy) * icdist
        return x, y
    if model == "brown_conrady":
        for _ in range(ITERATIONS):
            r2 = x * x + y * y
            icdist = 1.0 / (1.0 + ((k3 * r2 + k2) * r2 + k1) * r2)
            dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            dy = 2 * p2 * x * y + p1 * (r2 + 2 * y * y)
            x, y = (x0 - dx) * icdist, (y0 - dy) * icdist
        return x, y
    raise ValueError(f"cannot deproject pixels of a {model!r} image (RealSense cannot either)")


def normalized_rays(u: np.ndarray, v: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """(x, y) of the ray through pixel (u, v), such that the 3D point at depth z is (x z, y z, z)."""
    return _undistort((np.asarray(u, np.float64) - intr.ppx) / intr.fx,
                      (np.asarray(v, np.float64) - intr.ppy) / intr.fy, intr)


def normalized_ray(u: float, v: float, intr: Intrinsics) -> tuple[float, float]:
    """`normalized_rays` of one pixel in Python floats (the stem model asks for two rays per spear)."""
    return _undistort((float(u) - intr.ppx) / intr.fx, (float(v) - intr.ppy) / intr.fy, intr)


def deproject(u: np.ndarray, v: np.ndarray, z: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """3D points (N,3), camera optical frame, metres, of pixels (u, v) at depths z (metres)."""
    x, y = normalized_rays(u, v, intr)
    z = np.asarray(z, np.float64)
    out = np.empty((*np.broadcast_shapes(x.shape, z.shape), 3))  # np.stack costs more than the work
    np.multiply(x, z, out=out[..., 0])
    np.multiply(y, z, out=out[..., 1])
    out[..., 2] = z
    return out

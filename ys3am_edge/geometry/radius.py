"""Section radius from the visible arc, three ways, to choose by measurement (issue 3, item 3).

The camera sees the front half of each cylinder section at best: its depth points, seen in the
plane across the section's axis, lie on an arc. Estimators of the section radius:

- `three_point`: the paper's circle through the arc's left end, its point nearest the camera and its
  right end (eq. 10-13);
- `taubin`: the algebraic least-squares circle of Taubin (1991) over all arc points, in Chernov's
  SVD form;
- `geometric`: the geometric (orthogonal-distance) least-squares circle, Gauss-Newton from Taubin;
- the mask width with depth (what the section model uses: `StemModel.sections[i].radius_m`).

`arc_radii` applies the arc fits to one modelled stem; `eval geometry` grades all of them against
the simulator's true radii and prints the table.
"""

from __future__ import annotations

import numpy as np

from ys3am_edge.geometry.deproject import deproject
from ys3am_edge.types import Intrinsics, StemModel


def three_point(x: np.ndarray, y: np.ndarray) -> float:
    """Circle through the leftmost, the nearest (smallest y: towards the camera) and the rightmost point."""
    i, j, k = int(np.argmin(x)), int(np.argmin(y)), int(np.argmax(x))
    if len({i, j, k}) < 3:
        return float("nan")
    (x1, y1), (x2, y2), (x3, y3) = (x[i], y[i]), (x[j], y[j]), (x[k], y[k])
    d = 2.0 * (x1 * (y2 - y3) + x2 * (y3 - y1) + x3 * (y1 - y2))
    if abs(d) < 1e-15:
        return float("nan")
    s1, s2, s3 = x1 * x1 + y1 * y1, x2 * x2 + y2 * y2, x3 * x3 + y3 * y3
    cx = (s1 * (y2 - y3) + s2 * (y3 - y1) + s3 * (y1 - y2)) / d
    cy = (s1 * (x3 - x2) + s2 * (x1 - x3) + s3 * (x2 - x1)) / d
    return float(np.hypot(x1 - cx, y1 - cy))


def taubin(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """(cx, cy, r) of Taubin's algebraic circle fit."""
    xc, yc = x.mean(), y.mean()
    u, v = x - xc, y - yc
    z = u * u + v * v
    zm = z.mean()
    if not zm > 0:
        return float("nan"), float("nan"), float("nan")
    z0 = (z - zm) / (2.0 * np.sqrt(zm))
    _, _, vt = np.linalg.svd(np.stack([z0, u, v], axis=1), full_matrices=False)
    a = vt[2].copy()
    a0 = a[0] / (2.0 * np.sqrt(zm))
    if abs(a0) < 1e-15:
        return float("nan"), float("nan"), float("nan")
    a3 = -zm * a0
    cx, cy = -a[1] / a0 / 2.0 + xc, -a[2] / a0 / 2.0 + yc
    r = np.sqrt(max(a[1] ** 2 + a[2] ** 2 - 4.0 * a0 * a3, 0.0)) / abs(a0) / 2.0
    return float(cx), float(cy), float(r)


def geometric(x: np.ndarray, y: np.ndarray, iterations: int = 20) -> tuple[float, float, float]:
    """(cx, cy, r) minimising the sum of squared distances to the circle (Gauss-Newton)."""
    cx, cy, r = taubin(x, y)
    if not np.isfinite(r):
        return cx, cy, r
    for _ in range(iterations):
        dx, dy = x - cx, y - cy
        rho = np.hypot(dx, dy) + 1e-15
        res = rho - r
        J = np.stack([-dx / rho, -dy / rho, -np.ones_like(rho)], axis=1)
        step, *_ = np.linalg.lstsq(J, -res, rcond=None)
        cx, cy, r = cx + step[0], cy + step[1], r + step[2]
        if np.abs(step).max() < 1e-7:
            break
    return float(cx), float(cy), float(abs(r))


METHODS = ("three_point", "taubin", "geometric")


def arc_radii(stem: StemModel, mask: np.ndarray, depth_m: np.ndarray, intr: Intrinsics,
              min_points: int = 12) -> dict[str, np.ndarray]:
    """Per-section radius from each arc method (nan where a section has fewer than `min_points`
    raw depth points). Points: valid raw depth inside the mask, assigned to the section whose axis
    span contains them, expressed across that section's axis (x lateral, y away from the camera)."""
    out = {m: np.full(stem.n_sections, np.nan) for m in METHODS}
    v, u = np.nonzero(mask & (depth_m > 0))
    if len(u) == 0 or not stem.ok:
        return out
    P = deproject(u, v, depth_m[v, u], intr)
    for i, sec in enumerate(stem.sections):
        c, a = np.array(sec.center_m), np.array(sec.axis)
        q = P - c
        t = q @ a
        sel = np.abs(t) <= 0.5 * sec.length_m
        if sel.sum() < min_points:
            continue
        view = c / np.linalg.norm(c)
        e_y = view - (view @ a) * a  # away from the camera, across the axis
        e_y /= np.linalg.norm(e_y)
        e_x = np.cross(a, e_y)
        x, y = q[sel] @ e_x, q[sel] @ e_y
        out["three_point"][i] = three_point(x, y)
        out["taubin"][i] = taubin(x, y)[2]
        out["geometric"][i] = geometric(x, y)[2]
    return out

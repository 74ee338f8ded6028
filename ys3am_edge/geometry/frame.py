"""All spears of one frame: soil plane from the depth outside the masks, then each spear (their
pixel-level steps batched, stem.model_stems_pixels). SoilTracker keeps the plane over frames while
a cheap check says it still fits."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from ys3am_edge.geometry import single_thread as blas1
from ys3am_edge.geometry.deproject import deproject
from ys3am_edge.geometry.soil import fit_soil_plane
from ys3am_edge.geometry.stem import GeometryParams, model_stem_pixels, model_stems_pixels, order_soil_points, rejected
from ys3am_edge.types import Intrinsics, StemModel


@dataclass
class FrameGeometry:
    stems: list[StemModel]
    soil_plane: np.ndarray | None
    soil_rms_m: float
    timing_ms: dict = field(default_factory=dict)
    soil_points: np.ndarray | None = None  # the (subsampled) soil points the stems' local offsets used

    def to_json(self) -> dict:
        plane = None if self.soil_plane is None else [round(float(x), 6) for x in self.soil_plane]
        return {"stems": [s.to_json() for s in self.stems], "soil_plane": plane,
                "timing_ms": {k: round(v, 3) for k, v in self.timing_ms.items()}}


ROWS15 = np.ones((15, 1), np.uint8)
COLS15 = np.ones((1, 15), np.uint8)


def soil_points(depth_m: np.ndarray, masks_any: np.ndarray, intr: Intrinsics, stride: int = 6,
                max_distance_m: float = 2.0) -> np.ndarray:
    """3D points of valid depth away from every spear mask (dilated 7 px), on a pixel grid.

    Only the grid is evaluated: the 15x15 dilation is separable, so the masks are dilated along
    columns, the grid rows taken, then dilated along rows; depth is read on the grid (the same
    points, in the same order, as masking the full image)."""
    m = np.ascontiguousarray(masks_any, dtype=bool).view(np.uint8)
    rows = cv2.dilate(m, ROWS15)[::stride]
    near = cv2.dilate(np.ascontiguousarray(rows), COLS15)[:, ::stride]
    dg = depth_m[::stride, ::stride]
    ok = near == 0
    ok &= dg > 0
    ok &= dg < max_distance_m
    flat = ok.ravel().nonzero()[0]
    v, u = np.divmod(flat, ok.shape[1])
    return deproject(u * stride, v * stride, dg.ravel()[flat] if dg.flags.c_contiguous else dg[v, u], intr)


def _kth_pixels(mask: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The anchor pixels of near_spears: of the mask's pixels in raster order, 200 evenly spaced,
    every (200 // 40)-th of those. Found from per-row counts, without listing every pixel."""
    m8 = mask.view(np.uint8)
    per_row = cv2.reduce(m8, 1, cv2.REDUCE_SUM, dtype=cv2.CV_32S).ravel()
    cum = np.cumsum(per_row)
    n = int(cum[-1]) if len(cum) else 0
    if n == 0:
        return None, None
    num = min(n, 200)
    if num > 1:  # np.linspace(0, n - 1, num), its arithmetic without its overhead
        pick = np.arange(num) * ((n - 1) / (num - 1))
        pick[-1] = n - 1
        pick = pick.astype(int)
    else:
        pick = np.zeros(1, int)
    pick = pick[:: max(len(pick) // 40, 1)]
    rows = np.searchsorted(cum, pick, side="right")
    counts = per_row[rows]
    k = pick - (cum[rows] - counts)  # the k-th pixel of its row
    flat = mask[rows].ravel().nonzero()[0]  # the picked rows only, one after the other
    at = flat[np.cumsum(counts) - counts + k]
    return (at - np.arange(len(rows)) * mask.shape[1]).astype(np.intp), rows.astype(np.intp)


def near_spears(points: np.ndarray, labels: np.ndarray, depth_m: np.ndarray, intr: Intrinsics,
                radius_m: float = 0.25, spear_mask: np.ndarray | None = None) -> np.ndarray:
    """Soil points within `radius_m` of some spear's pixels: the ridge top the spears stand on, not
    the furrow or the next ridge, which are parallel planes the camera may see more of.

    The spears are ~40 anchor pixels spread over them; a point is near when 2 p.a - |a|^2 >
    |p|^2 - r^2 for some anchor a: one matrix product (anchors x points, so that the maximum runs
    across rows) instead of a points x anchors distance table, in float32 about the anchors' mean
    (a point's decision changes only within ~1e-7 m of the 0.25 m sphere). `spear_mask`: labels > 0,
    if the caller has it."""
    if len(points) == 0:
        return points
    valid = depth_m > 0
    valid &= (labels > 0) if spear_mask is None else spear_mask
    u, v = _kth_pixels(valid)
    if u is None:
        return points
    a = deproject(u, v, depth_m[v, u], intr)
    c = a.sum(axis=0) / len(a)
    a = a - c
    lhs = np.empty((len(a), 4), np.float32)
    lhs[:, :3] = 2.0 * a
    lhs[:, 3] = -np.einsum("ij,ij->i", a, a)
    q = points - c
    pts_h = np.empty((4, len(points)), np.float32)
    pts_h[:3] = q.T
    pts_h[3] = 1.0
    near = blas1.matmul_cols(lhs, pts_h).max(axis=0) > np.einsum("ij,ij->i", q, q) - radius_m * radius_m
    return points[near] if np.count_nonzero(near) >= 200 else points


@dataclass(frozen=True)
class Soil:
    plane: np.ndarray | None
    rms_m: float
    local_points: np.ndarray  # subsampled soil points for the stems' local soil height, in cell order


def _local(pts: np.ndarray) -> np.ndarray:
    """Enough soil points for a local median, cheap to search: every k-th, ordered by 5 cm (y, x)
    cells (a spear looks only at the cells around its base)."""
    return order_soil_points(pts[:: max(len(pts) // 4000, 1)])


def fit_soil(labels: np.ndarray, depth_m: np.ndarray, intr: Intrinsics) -> Soil:
    """The soil plane from the depth away from the spears of `labels`, near them. The loop may pass
    the previous frame's labels, to fit the soil while the models look at this frame."""
    spear = labels > 0
    pts = near_spears(soil_points(depth_m, spear, intr), labels, depth_m, intr, spear_mask=spear)
    plane, rms = fit_soil_plane(pts)
    return Soil(plane, rms, _local(pts))


class SoilTracker:
    """The soil plane carried over from frame to frame while it still fits: a camera that moved
    little sees the same ridge, and checking the old plane costs a fraction of a fit.

    `fit(labels, depth_m, intr)` returns a `Soil` as `fit_soil` does. It first takes this frame's
    soil points (the grid of `soil_points`); with a plane fitted fewer than `max_age` frames ago it
    checks ~`check_points` of them: the plane is kept when their share within `inlier_m` of it has
    not dropped by more than `max_inlier_drop` since the fit and the median offset of those inliers
    is within `max_offset_m` (a camera that rose or tilted moves the plane by more). Otherwise, and
    without a plane, `fit_soil`'s near-spear selection and RANSAC run again. The stems' local soil
    points are this frame's either way. `refits` / `reuses` count the outcomes, `last_refit` says
    what the last call did; `reset()` forces a refit (a new row, a jump in the odometry)."""

    def __init__(self, max_age: int = 10, check_points: int = 300, inlier_m: float = 0.01,
                 max_inlier_drop: float = 0.1, max_offset_m: float = 0.003):
        self.max_age, self.check_points, self.inlier_m = max_age, check_points, inlier_m
        self.max_inlier_drop, self.max_offset_m = max_inlier_drop, max_offset_m
        self.soil: Soil | None = None
        self.age = 0  # frames since the fit, that one included
        self.inlier_share = 0.0  # of the check sample, on the frame of the fit
        self.refits = self.reuses = 0
        self.last_refit = False

    def reset(self) -> None:
        self.soil = None

    def _stats(self, plane: np.ndarray, pts: np.ndarray) -> tuple[float, float]:
        """Inlier share and median signed offset of the inliers of ~check_points of `pts`."""
        sample = pts[:: max(len(pts) // self.check_points, 1)]
        if not len(sample):
            return 0.0, float("inf")
        res = blas1.matmul(sample, plane[:3]) + plane[3]
        inl = res[np.abs(res) < self.inlier_m]
        return len(inl) / len(res), (float(np.median(inl)) if len(inl) else float("inf"))

    def still_fits(self, pts: np.ndarray) -> bool:
        """Whether the current plane may serve this frame, whose soil points are `pts`."""
        if self.soil is None or self.soil.plane is None or self.age >= self.max_age:
            return False
        share, offset = self._stats(self.soil.plane, pts)
        return share >= self.inlier_share - self.max_inlier_drop and abs(offset) <= self.max_offset_m

    def fit(self, labels: np.ndarray, depth_m: np.ndarray, intr: Intrinsics) -> Soil:
        spear = labels > 0
        pts = soil_points(depth_m, spear, intr)
        if self.still_fits(pts):
            self.age += 1
            self.reuses += 1
            self.last_refit = False
            return Soil(self.soil.plane, self.soil.rms_m, _local(pts))
        near = near_spears(pts, labels, depth_m, intr, spear_mask=spear)
        plane, rms = fit_soil_plane(near)
        self.soil = Soil(plane, rms, _local(near))
        self.age = 1
        self.refits += 1
        self.last_refit = True
        if plane is not None:
            self.inlier_share = self._stats(plane, pts)[0]
        return self.soil


def spear_pixels(labels: np.ndarray) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """(k, columns, rows) of every label k > 0, pixels in raster order (int32 arrays): one scan of
    the image (cv2.findNonZero is ~15x faster than np.nonzero on a 2D array), then one compare per
    label."""
    lab_img = np.asarray(labels)
    pts = cv2.findNonZero((lab_img > 0).view(np.uint8))
    if pts is None or not len(pts):
        return []
    us, vs = np.ascontiguousarray(pts.reshape(-1, 2).T)  # int32, raster order
    lab = lab_img.ravel()[vs * lab_img.shape[1] + us]
    top = lab.max()
    if lab.dtype.kind in "uib" and top <= 64:  # few labels: one compare each, absent ones skipped
        ids = range(1, int(top) + 1)
    elif lab.dtype.kind in "uib" and top < 1 << 16:
        ids = np.flatnonzero(np.bincount(lab)).tolist()
    else:
        ids = np.unique(lab).tolist()
    if len(ids) == 1:
        return [(int(ids[0]), us, vs)]
    out = []
    for k in ids:
        at = (lab == k).nonzero()[0]  # (the method: np.flatnonzero adds a wrapper and a ravel)
        if len(at):
            out.append((int(k), us[at], vs[at]))
    return out


def model_frame(labels: np.ndarray, depth_m: np.ndarray, intr: Intrinsics,
                params: GeometryParams = GeometryParams(), soil: Soil | None = None) -> FrameGeometry:
    """Model every spear k > 0 of an instance-label image. Never raises for one bad spear: it is
    rejected with a reason code instead. `soil`: a plane fitted already (else fitted here)."""
    timing = {}
    t0 = time.perf_counter()
    if soil is None:
        soil = fit_soil(labels, depth_m, intr)
    plane, rms, local = soil.plane, soil.rms_m, soil.local_points
    timing["soil_plane"] = (time.perf_counter() - t0) * 1e3
    t1 = time.perf_counter()
    spears = spear_pixels(labels)
    try:  # all spears' pixel-level steps in shared numpy calls
        stems = model_stems_pixels(spears, depth_m, intr, plane, params, local)
    except (np.linalg.LinAlgError, ValueError, FloatingPointError, ZeroDivisionError):
        stems = []  # one spear broke the batch: model them one by one to tell which
        for k, us, vs in spears:
            try:
                stems.append(model_stem_pixels(k, us, vs, depth_m, intr, plane, params, local))
            except (np.linalg.LinAlgError, ValueError, FloatingPointError, ZeroDivisionError) as err:
                stems.append(rejected(k, f"model_error:{type(err).__name__}"))
    timing["stems"] = (time.perf_counter() - t1) * 1e3
    timing["per_stem"] = timing["stems"] / max(len(spears), 1)
    return FrameGeometry(stems, plane, rms, timing, local)

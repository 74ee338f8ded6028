"""All spears of one frame: soil plane from the depth outside the masks, then each spear."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from ys3am_edge.geometry.deproject import deproject
from ys3am_edge.geometry.soil import fit_soil_plane
from ys3am_edge.geometry.stem import GeometryParams, model_stem_pixels, rejected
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


def soil_points(depth_m: np.ndarray, masks_any: np.ndarray, intr: Intrinsics, stride: int = 6,
                max_distance_m: float = 2.0) -> np.ndarray:
    """3D points of valid depth away from every spear mask (dilated 7 px), on a pixel grid."""
    away = cv2.dilate(masks_any.astype(np.uint8), np.ones((15, 15), np.uint8)) == 0
    sub = np.zeros_like(away)
    sub[::stride, ::stride] = True
    sel = away & sub & (depth_m > 0) & (depth_m < max_distance_m)
    v, u = np.nonzero(sel)
    return deproject(u, v, depth_m[v, u], intr)


def near_spears(points: np.ndarray, labels: np.ndarray, depth_m: np.ndarray, intr: Intrinsics,
                radius_m: float = 0.25) -> np.ndarray:
    """Soil points within `radius_m` of some spear's pixels: the ridge top the spears stand on, not
    the furrow or the next ridge, which are parallel planes the camera may see more of."""
    v, u = np.nonzero((labels > 0) & (depth_m > 0))
    if len(u) == 0 or len(points) == 0:
        return points
    pick = np.linspace(0, len(u) - 1, min(len(u), 200)).astype(int)
    anchors = deproject(u[pick], v[pick], depth_m[v[pick], u[pick]], intr)
    a = anchors[:: max(len(anchors) // 40, 1)]
    # squared distances to every anchor in one matrix product: |p|^2 + |a|^2 - 2 p.a
    d2 = np.einsum("ij,ij->i", points, points)[:, None] + np.einsum("ij,ij->i", a, a)[None, :] - 2.0 * (points @ a.T)
    near = (d2 < radius_m * radius_m).any(axis=1)
    return points[near] if near.sum() >= 200 else points


@dataclass(frozen=True)
class Soil:
    plane: np.ndarray | None
    rms_m: float
    local_points: np.ndarray  # subsampled soil points for the stems' local soil height


def fit_soil(labels: np.ndarray, depth_m: np.ndarray, intr: Intrinsics) -> Soil:
    """The soil plane from the depth away from the spears of `labels`, near them. The loop may pass
    the previous frame's labels, to fit the soil while the models look at this frame."""
    pts = soil_points(depth_m, labels > 0, intr)
    pts = near_spears(pts, labels, depth_m, intr)
    plane, rms = fit_soil_plane(pts)
    return Soil(plane, rms, pts[:: max(len(pts) // 4000, 1)])  # enough for a local median, cheap to search


def model_frame(labels: np.ndarray, depth_m: np.ndarray, intr: Intrinsics,
                params: GeometryParams = GeometryParams(), soil: Soil | None = None) -> FrameGeometry:
    """Model every spear k > 0 of an instance-label image. Never raises for one bad spear: it is
    rejected with a reason code instead. `soil`: a plane fitted already (else fitted here)."""
    timing = {}
    t0 = time.perf_counter()
    vs, us = np.nonzero(labels)
    lab = labels[vs, us]
    ids = [int(k) for k in np.unique(lab)]
    if soil is None:
        soil = fit_soil(labels, depth_m, intr)
    plane, rms, local = soil.plane, soil.rms_m, soil.local_points
    timing["soil_plane"] = (time.perf_counter() - t0) * 1e3
    t1 = time.perf_counter()
    stems = []
    for k in ids:
        try:
            sel = lab == k
            stems.append(model_stem_pixels(k, us[sel], vs[sel], depth_m, intr, plane, params, local))
        except (np.linalg.LinAlgError, ValueError, FloatingPointError, ZeroDivisionError) as err:
            stems.append(rejected(k, f"model_error:{type(err).__name__}"))
    timing["stems"] = (time.perf_counter() - t1) * 1e3
    timing["per_stem"] = timing["stems"] / max(len(ids), 1)
    return FrameGeometry(stems, plane, rms, timing, local)

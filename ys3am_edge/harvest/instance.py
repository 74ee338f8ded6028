"""One spear instance, carried whole from the detector to the cut target.

The detection (box, score, class), the label its mask was written under, what the mask looks like
and, after geometry, its stem model travel together in one `Instance`: no stage pairs stems and
detections by a list-index convention, and no stage invents a score. An instance without a
detection (a label image given from outside, e.g. the simulator's truth masks) has `detection =
None` and is never confident.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from ys3am_edge.geometry.frame import spear_pixels
from ys3am_edge.types import Detection, StemModel


@dataclass(frozen=True)
class MaskShape:
    """What the mask alone says about the instance."""

    pixels: int  # the pixels it kept in the label image (overlaps go to the more confident one)
    in_box: float  # share of those pixels inside the detection's box (1.0 without a detection)
    two_ridges: float  # share of the bins along its main axis whose cross-section is two runs

    def to_json(self) -> dict:
        return {"pixels": self.pixels, "in_box": round(self.in_box, 4), "two_ridges": round(self.two_ridges, 4)}


@dataclass(frozen=True)
class Instance:
    label: int  # its value in the instance-label image
    detection: Detection | None
    mask: MaskShape | None = None
    stem: StemModel | None = None

    @property
    def score(self) -> float | None:
        return None if self.detection is None else float(self.detection.score)

    def to_json(self) -> dict:
        d = self.detection
        return {"label": self.label,
                "box": None if d is None else [round(float(x), 1) for x in d.box_xyxy],
                "score": None if d is None else round(float(d.score), 4),
                "class_id": None if d is None else int(d.class_id),
                "mask": None if self.mask is None else self.mask.to_json()}


def two_ridge_share(us: np.ndarray, vs: np.ndarray, bin_px: float = 3.0, min_gap_px: int = 2) -> float:
    """Share of the 3 px bins along the mask's principal axis whose cross-section has two or more
    runs separated by at least `min_gap_px` empty pixels: two spears merged into one mask show as
    two ridges over much of their length; one spear (even bent or partly occluded) rarely does."""
    if len(us) < 20:
        return 0.0
    # principal axis from the 2x2 moments, in closed form (one-dimensional sums: an (N, 2) array's
    # axis-0 mean and numpy's eigh cost ~5x more on a 3000-pixel mask)
    du = us - us.mean()
    dv = vs - vs.mean()
    th = 0.5 * np.arctan2(2.0 * float(du @ dv), float(du @ du) - float(dv @ dv))
    c, sn = np.cos(th), np.sin(th)
    s = du * c + dv * sn  # along the axis
    t = dv * c - du * sn  # across it
    b = ((s - s.min()) * (1.0 / bin_px)).astype(np.int64)  # >= 0: truncation is floor
    ti = np.rint(t - t.min()).astype(np.int64)
    nb, nt = int(b.max()) + 1, int(ti.max()) + 1
    occ = np.zeros((nb, nt + 2), bool)
    occ[b, ti + 1] = True
    # runs per bin: rising edges of the occupancy, after closing gaps narrower than min_gap_px
    closed = occ.copy()
    for g in range(1, min_gap_px):
        closed[:, 1:-g] |= occ[:, :-g - 1] & occ[:, g + 1:]
    runs = (closed[:, 1:] & ~closed[:, :-1]).sum(axis=1)
    filled = occ.any(axis=1)
    return float((runs[filled] >= 2).mean()) if filled.any() else 0.0


def label_pixels(labels: np.ndarray, windows: dict[int, tuple[int, int, int, int]] | None = None
                 ) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """label -> (columns us, rows vs) of its pixels. With `windows` (label -> x0, y0, x1, y1 that
    holds all its pixels, as the segmenter wrote them), each label is searched only in its window."""
    if windows:
        out = {}
        for k, (x0, y0, x1, y1) in windows.items():
            # cv2.findNonZero: the same pixels in the same raster order as np.nonzero, ~2.4x faster here
            pts = cv2.findNonZero(np.equal(labels[y0:y1, x0:x1], k).view(np.uint8))
            if pts is not None:
                p = pts.reshape(-1, 2)
                out[k] = (p[:, 0] + x0, p[:, 1] + y0)
        return dict(sorted(out.items()))
    return {k: (us, vs) for k, us, vs in spear_pixels(labels)}


def instances_from_labels(labels: np.ndarray, detections: dict[int, Detection] | None = None,
                          windows: dict[int, tuple[int, int, int, int]] | None = None) -> list[Instance]:
    """The instances of a label image; `detections` maps each label to the detection its mask was
    segmented from (label -> Detection, as the segmentation wrote it). Labels without an entry get
    `detection = None`. `windows`: where each label's pixels are (see `label_pixels`)."""
    detections = detections or {}
    out = []
    for k, (u, v) in label_pixels(labels, windows).items():
        det = detections.get(k)
        if det is not None:
            x0, y0, x1, y1 = det.box_xyxy
            in_box = float(np.mean((u >= x0 - 1) & (u < x1 + 1) & (v >= y0 - 1) & (v < y1 + 1)))
        else:
            in_box = 1.0
        out.append(Instance(k, det, MaskShape(len(u), in_box, two_ridge_share(u, v))))
    return out


def attach_stems(instances: list[Instance], stems: list[StemModel]) -> list[Instance]:
    """Each stem model joined to the instance whose label it was modelled from (stem_id = label);
    a stem with no such instance becomes one without a detection."""
    by_label = {s.stem_id: s for s in stems}
    out = [replace(i, stem=by_label.pop(i.label, None)) for i in instances]
    out += [Instance(k, None, None, s) for k, s in by_label.items()]
    return out

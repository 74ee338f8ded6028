"""Detector + segmenter as one stage pair: RGB -> detections -> an instance-label image.

Used by the harvest loop and by `ys3am-edge process` without `--labels`, so both run the same code.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ys3am_edge.config import CONFIDENCE_FALLBACK
from ys3am_edge.errors import UserError
from ys3am_edge.perception.detector import Detector
from ys3am_edge.perception.segmenter import Segmenter
from ys3am_edge.types import Detection

REPO_ROOT = Path(__file__).resolve().parents[2]


def resolve_model(path: str) -> Path:
    """A configured model path: absolute as is; relative, from the checkout/install root, then the
    working directory."""
    p = Path(path)
    if p.is_absolute():
        return p
    for base in (REPO_ROOT, Path.cwd()):
        if (base / p).exists():
            return base / p
    raise UserError(f"model {path}: no such file (looked in {REPO_ROOT} and {Path.cwd()})")


class Perception:
    def __init__(self, detector: Detector, segmenter: Segmenter, max_spears: int = 20):
        self.detector = detector
        self.segmenter = segmenter
        self.max_spears = max_spears
        self.confidence_source = "given"

    @property
    def card(self) -> dict | None:
        """The detector's model card (its `operating_threshold` sets defaults, see perception/operating.py)."""
        return self.detector.session.card

    @classmethod
    def from_config(cls, m) -> Perception:
        """Models from `[models]`; the detector's confidence is `m.confidence` when set, else the
        card's operating threshold, else CONFIDENCE_FALLBACK; its view width likewise
        `m.detector_view_width_px`, else the card's `view_width_px`, else one pass."""
        from ys3am_edge.perception.operating import resolve

        path = resolve_model(m.detector)
        det = Detector.open(path, m.provider, m.detector_threads, True, CONFIDENCE_FALLBACK, m.iou)
        where = f"detector model card {path.with_suffix('.json').name}"
        det.conf, source = resolve(m.confidence, det.session.card, CONFIDENCE_FALLBACK, where)
        det.use_configured_view(m.detector_view_width_px, where)
        seg = Segmenter.open(resolve_model(m.segmenter), m.provider, m.segmenter_threads, True)
        _check_roles(det, seg)
        p = cls(det, seg, m.max_spears)
        p.confidence_source = source
        return p

    def detect(self, rgb: np.ndarray) -> list[Detection]:
        """The spears of a frame, most confident first, at most `max_spears`."""
        return self.detect_classes(rgb)[0]

    def detect_classes(self, rgb: np.ndarray) -> tuple[list[Detection], list[Detection]]:
        """(spears as `detect` gives them, the other classes' boxes: mother stalks for a detector
        with that class; never segmented nor cut, drawn so a person sees what the head saw)."""
        every = sorted(self.detector.detect_all(rgb), key=lambda d: -d.score)
        spears = [d for d in every if self.detector.is_spear(d)]
        return spears[: self.max_spears], [d for d in every if not self.detector.is_spear(d)]

    def segment(self, rgb: np.ndarray, dets: list[Detection]) -> np.ndarray:
        """uint16 instance labels (k = detection k-1, 1-based); where masks overlap the more confident
        detection keeps the pixel."""
        return self._segment(rgb, dets)[0]

    def _segment(self, rgb: np.ndarray, dets: list[Detection]) -> tuple[np.ndarray, np.ndarray]:
        labels = np.zeros(rgb.shape[:2], np.uint16)
        if not dets:
            return labels, np.zeros((0, 4), np.int64)
        win, masks = self.segmenter.windows(rgb, np.array([d.box_xyxy for d in dets], np.float32))
        for k in range(len(dets) - 1, -1, -1):  # least confident first, so the most confident wins
            if masks[k].size:
                x0, y0, x1, y1 = win[k]
                labels[y0:y1, x0:x1][masks[k]] = k + 1
        return labels, win

    def segment_instances(self, rgb: np.ndarray, dets: list[Detection]) -> tuple[np.ndarray, list]:
        """The label image and its `Instance`s: each carries the detection its mask was written
        from, paired here, where the labels are written (harvest/instance.py). Each label's pixels
        lie inside its crop window, so they are searched for there, not over the whole image."""
        from ys3am_edge.harvest.instance import instances_from_labels

        labels, win = self._segment(rgb, dets)
        return labels, instances_from_labels(labels, {k + 1: d for k, d in enumerate(dets)},
                                             {k + 1: tuple(int(x) for x in w) for k, w in enumerate(win)})


def _check_roles(det, seg) -> None:
    """Each model fits its role's contract (a segmenter configured as the detector is one line at
    start-up, not a READY service that fails every frame)."""
    from ys3am_edge.perception.session import check_contract

    check_contract(det.session, "detector")
    check_contract(seg.session, "segmenter")

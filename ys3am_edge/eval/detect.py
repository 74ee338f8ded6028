"""Detection metrics on any YOLO-seg / COCO dataset: precision, recall, F1, AP at IoU 0.5 and at
the paper's IoU 0.2, and the paper's Table 7 (P/R/F1 for confidence 0.5-0.9).

Matching is greedy by score: a detection is a true positive if its IoU with a not yet matched
ground-truth box is at least the threshold. AP is the area under the interpolated P-R curve.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ys3am_edge.data import Dataset
from ys3am_edge.errors import UserError
from ys3am_edge.progress import Progress


def intersection_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) intersection areas of xyxy boxes a (N,4) and b (M,4)."""
    a = np.asarray(a, float).reshape(-1, 4)
    b = np.asarray(b, float).reshape(-1, 4)
    ix0 = np.maximum(a[:, None, 0], b[None, :, 0])
    iy0 = np.maximum(a[:, None, 1], b[None, :, 1])
    ix1 = np.minimum(a[:, None, 2], b[None, :, 2])
    iy1 = np.minimum(a[:, None, 3], b[None, :, 3])
    return np.clip(ix1 - ix0, 0, None) * np.clip(iy1 - iy0, 0, None)


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = np.asarray(a, float).reshape(-1, 4)
    b = np.asarray(b, float).reshape(-1, 4)
    inter = intersection_matrix(a, b)
    aa = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    ab = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    return inter / np.maximum(aa[:, None] + ab[None, :] - inter, 1e-9)


def match_pairs(pred: np.ndarray, scores: np.ndarray, gt: np.ndarray, thr: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """Greedy matching by score: (per prediction: matched, per ground truth: matched). Equal scores
    keep their given order (stable), so matching a score-thresholded subset gives the same pairs."""
    order = np.argsort(-np.asarray(scores, float), kind="stable")
    iou = iou_matrix(np.asarray(pred)[order], gt)
    used = np.zeros(iou.shape[1], bool)
    hit = np.zeros(len(order), bool)
    for i in range(len(order)):
        if iou.shape[1] == 0:
            break
        cand = np.where(used, -1.0, iou[i])
        j = int(np.argmax(cand))
        if cand[j] >= thr:
            used[j] = True
            hit[i] = True
    out = np.zeros(len(order), bool)
    out[order] = hit
    return out, used


def match(pred: np.ndarray, scores: np.ndarray, gt: np.ndarray, thr: float) -> np.ndarray:
    """Per prediction (in score order): 1 if it matches an unmatched ground truth."""
    return match_pairs(pred, scores, gt, thr)[0]


def match_counts(pred: np.ndarray, gt: np.ndarray, thr: float) -> tuple[int, int, int]:
    """(tp, fp, fn) for one image, predictions taken in the order given (already score-sorted)."""
    hit = match(pred, -np.arange(len(pred), dtype=float), gt, thr) if len(pred) else np.zeros(0, bool)
    tp = int(hit.sum())
    return tp, len(pred) - tp, len(gt) - tp


def average_precision(scores: np.ndarray, hits: np.ndarray, n_gt: int) -> float:
    if n_gt == 0:
        return float("nan")
    order = np.argsort(-scores)
    h = hits[order].astype(float)
    tp = np.cumsum(h)
    fp = np.cumsum(1 - h)
    rec = tp / n_gt
    prec = tp / np.maximum(tp + fp, 1e-9)
    mrec = np.concatenate([[0], rec, [1]])
    mpre = np.concatenate([[1], prec, [0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    idx = np.nonzero(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1]))


def pooled(per_image: list[tuple[np.ndarray, np.ndarray, np.ndarray]], iou_thr: float
           ) -> tuple[np.ndarray, np.ndarray, int]:
    """All images' detection scores, whether each matched at `iou_thr`, and the ground-truth count."""
    s_all, h_all = [np.zeros(0)], [np.zeros(0, bool)]
    n_gt = 0
    for pb, ps, gt in per_image:
        n_gt += len(gt)
        s_all.append(np.asarray(ps, float))
        h_all.append(match(pb, ps, gt, iou_thr))
    return np.concatenate(s_all), np.concatenate(h_all), n_gt


def prf_at(scores: np.ndarray, hits: np.ndarray, n_gt: int, conf: float) -> dict:
    """Precision, recall, F1 and the counts of the detections scored at least `conf`."""
    sel = scores >= conf
    tp = int(hits[sel].sum())
    n = int(sel.sum())
    p = tp / max(n, 1)
    r = tp / max(n_gt, 1)
    return {"precision": p, "recall": r, "f1": 2 * p * r / (p + r) if p + r else 0.0, "tp": tp, "fp": n - tp,
            "fn": n_gt - tp}


def pr_curve(scores: np.ndarray, hits: np.ndarray, n_gt: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(recall, precision, threshold) for every distinct score, highest threshold first: keeping the
    detections scored >= threshold[i] gives recall[i] and precision[i]."""
    if len(scores) == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    order = np.argsort(-scores, kind="stable")
    s = scores[order]
    tp = np.cumsum(hits[order])
    last = np.nonzero(np.append(s[1:] != s[:-1], True))[0]  # last detection of each run of equal scores
    tp = tp[last].astype(float)
    n = (last + 1).astype(float)
    return tp / max(n_gt, 1), tp / n, s[last]


def evaluate_detections(per_image: list[tuple[np.ndarray, np.ndarray, np.ndarray]], iou_thr: float = 0.5,
                        conf: float = 0.5) -> dict:
    """`per_image`: (pred boxes, scores, gt boxes) in the same pixel units. AP (`map50` at `iou_thr`,
    `map20` at IoU 0.2) is None when there is no ground truth at all."""
    scores, hits, n_gt = pooled(per_image, iou_thr)
    _, hits20, _ = pooled(per_image, 0.2)

    def ap(h):
        return average_precision(scores, h, n_gt) if n_gt else None

    at = prf_at(scores, hits, n_gt, conf)
    return {"images": len(per_image), "instances": n_gt, "precision": at["precision"], "recall": at["recall"],
            "f1": at["f1"], "tp": at["tp"], "fp": at["fp"], "fn": at["fn"],
            "map50": ap(hits), "map20": ap(hits20), "iou": iou_thr, "conf": conf,
            "per_conf": [{"conf": c, **{k: v for k, v in prf_at(scores, hits, n_gt, c).items()
                                        if k in ("precision", "recall", "f1")}}
                         for c in (0.5, 0.6, 0.7, 0.8, 0.9)]}


@dataclass
class ImageResult:
    """One readable image: every detection down to the evaluation floor (boxes in image pixels,
    scores) and the ground-truth boxes in pixels; `sample` indexes the dataset's samples."""

    sample: int
    width: int
    height: int
    boxes: np.ndarray
    scores: np.ndarray
    gt: np.ndarray


@dataclass
class DetectRun:
    """What one pass of a detector over a dataset leaves: per image results only (no pixels)."""

    dataset: Dataset
    images: list[ImageResult] = field(default_factory=list)
    unreadable: list[Path] = field(default_factory=list)
    mask_ious: list[float] = field(default_factory=list)
    segmenter: object | None = None  # the open Segmenter, when one was given
    view_width: int = 0  # the frame width the detector saw (its input width: one letterboxed pass)

    def per_image(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        return [(r.boxes, r.scores, r.gt) for r in self.images]


FLOOR = 0.01  # detections are kept down to this score so that every threshold above it can be scored


def run_detector(data: str, model: Path, conf: float = 0.5, threads: int = 2,
                 segmenter: Path | None = None, view_width: int | None = None) -> DetectRun:
    """Run the detector over every image of `data`; with `segmenter`, also mask IoUs: each
    ground-truth spear matched (IoU 0.5) by a detection at `conf` is segmented from that detection's
    box, with all the image's detections at `conf` as its neighbours (as the loop does), and
    compared with its polygon. `view_width`: the detector's tiled view (config
    `models.detector_view_width_px`); None: the model card's `view_width_px` (the view it was trained
    for) as the runtime takes it, else one letterboxed pass. No readable image at all is a UserError."""
    from ys3am_edge.data import read_any
    from ys3am_edge.perception.detector import Detector
    from ys3am_edge.perception.segmenter import Segmenter

    ds = read_any(data)
    if not ds.samples:
        raise UserError(f"--data {data}: no images found")
    det = Detector.open(model, threads=threads, conf=FLOOR, require_card=False)
    det.use_configured_view(view_width)
    seg = Segmenter.open(segmenter, threads=threads, require_card=False) if segmenter else None
    run = DetectRun(ds, segmenter=seg, view_width=det.view_width or det.size)
    progress = Progress(len(ds.samples), "eval detect", "images")
    for k, s in enumerate(ds.samples):
        img = cv2.imread(str(s.image), cv2.IMREAD_COLOR)
        progress.update()
        if img is None:
            run.unreadable.append(s.image)
            continue
        rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        h, w = rgb.shape[:2]
        dets = det(rgb)
        pb = np.array([d.box_xyxy for d in dets]).reshape(-1, 4)
        ps = np.array([d.score for d in dets], float)
        gt = np.array([i.box for i in s.instances], float).reshape(-1, 4) * [w, h, w, h]
        run.images.append(ImageResult(k, w, h, pb, ps, gt))
        if seg is not None and len(gt):
            sel = ps >= conf
            if sel.any():
                iou = iou_matrix(pb[sel], gt)
                j = iou.argmax(axis=0)  # best detection for each ground truth
                ok = iou[j, np.arange(len(gt))] >= 0.5
                if ok.any():
                    # every box at conf goes in, as in the loop: each mask is cut against its neighbours
                    masks = seg(rgb, pb[sel])[j[ok]]
                    for m, inst in zip(masks, [s.instances[i] for i in np.nonzero(ok)[0]]):
                        run.mask_ious.append(mask_iou(m, inst.polygon))
    if not run.images:
        first = run.unreadable[0] if run.unreadable else data
        raise UserError(f"--data {data}: not one of its {len(ds.samples)} image files could be read (first: {first})")
    return run


def polygon_mask(polygon: np.ndarray, w: int, h: int) -> np.ndarray:
    """Boolean (h, w) mask of a normalised polygon."""
    g = np.zeros((h, w), np.uint8)
    cv2.fillPoly(g, [np.round(np.asarray(polygon) * [w, h]).astype(np.int32)], 1)
    return g.astype(bool)


def mask_iou(mask: np.ndarray, polygon: np.ndarray) -> float:
    """IoU of a boolean (h, w) mask with a normalised polygon on the same image."""
    g = polygon_mask(polygon, mask.shape[1], mask.shape[0])
    return float((mask & g).sum() / max((mask | g).sum(), 1))


def summarise(run: DetectRun, iou_thr: float = 0.5, conf: float = 0.5) -> dict:
    res = evaluate_detections(run.per_image(), iou_thr, conf)
    res["mask_miou"] = float(np.mean(run.mask_ious)) if run.mask_ious else None
    res["mask_instances"] = len(run.mask_ious)
    res["skipped_label_lines"] = len(run.dataset.problems)
    res["unreadable_images"] = len(run.unreadable)
    res["view_width"] = run.view_width
    return res


def eval_detect(data: str, model: Path, iou_thr: float = 0.5, conf: float = 0.5, threads: int = 2,
                segmenter: Path | None = None) -> dict:
    """Detector metrics (see `run_detector` and `evaluate_detections`)."""
    return summarise(run_detector(data, model, conf, threads, segmenter), iou_thr, conf)

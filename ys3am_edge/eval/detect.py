"""Detection metrics on any YOLO-seg / COCO dataset: precision, recall, F1, AP at IoU 0.5 and at
the paper's IoU 0.2, and the paper's Table 7 (P/R/F1 for confidence 0.5-0.9).

Matching is greedy by score: a detection is a true positive if its IoU with a not yet matched
ground-truth box is at least the threshold. AP is the area under the interpolated P-R curve.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ys3am_edge.progress import Progress


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = np.asarray(a, float).reshape(-1, 4)
    b = np.asarray(b, float).reshape(-1, 4)
    ix0 = np.maximum(a[:, None, 0], b[None, :, 0])
    iy0 = np.maximum(a[:, None, 1], b[None, :, 1])
    ix1 = np.minimum(a[:, None, 2], b[None, :, 2])
    iy1 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(ix1 - ix0, 0, None) * np.clip(iy1 - iy0, 0, None)
    aa = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    ab = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    return inter / np.maximum(aa[:, None] + ab[None, :] - inter, 1e-9)


def match(pred: np.ndarray, scores: np.ndarray, gt: np.ndarray, thr: float) -> np.ndarray:
    """Per prediction (in score order): 1 if it matches an unmatched ground truth."""
    order = np.argsort(-np.asarray(scores))
    iou = iou_matrix(np.asarray(pred)[order], gt)
    used = np.zeros(len(gt), bool)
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
    return out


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


def evaluate_detections(per_image: list[tuple[np.ndarray, np.ndarray, np.ndarray]], iou_thr: float = 0.5,
                        conf: float = 0.5) -> dict:
    """`per_image`: (pred boxes, scores, gt boxes) in the same pixel units."""
    s_all, h50, h20 = [], [], []
    n_gt = 0
    for pb, ps, gt in per_image:
        n_gt += len(gt)
        s_all.append(np.asarray(ps, float))
        h50.append(match(pb, ps, gt, iou_thr))
        h20.append(match(pb, ps, gt, 0.2))
    scores = np.concatenate(s_all) if s_all else np.zeros(0)
    hits = np.concatenate(h50) if h50 else np.zeros(0, bool)
    hits20 = np.concatenate(h20) if h20 else np.zeros(0, bool)

    def prf(c):
        sel = scores >= c
        tp = int(hits[sel].sum())
        p = tp / max(int(sel.sum()), 1)
        r = tp / max(n_gt, 1)
        return p, r, (2 * p * r / (p + r) if p + r else 0.0)

    p, r, f1 = prf(conf)
    return {"images": len(per_image), "instances": n_gt, "precision": p, "recall": r, "f1": f1,
            "map50": average_precision(scores, hits, n_gt), "map20": average_precision(scores, hits20, n_gt),
            "iou": iou_thr, "conf": conf,
            "per_conf": [dict(zip(("conf", "precision", "recall", "f1"), (c, *prf(c))))
                         for c in (0.5, 0.6, 0.7, 0.8, 0.9)]}


def eval_detect(data: str, model: Path, iou_thr: float = 0.5, conf: float = 0.5, threads: int = 2,
                segmenter: Path | None = None) -> dict:
    """Detector metrics; with `segmenter`, also mask mIoU: each ground-truth spear matched (IoU 0.5)
    by a detection at `conf` is segmented from that detection's box and compared with its polygon."""
    from ys3am_edge.data import read_any
    from ys3am_edge.perception.detector import Detector
    from ys3am_edge.perception.segmenter import Segmenter

    ds = read_any(data)
    det = Detector.open(model, threads=threads, conf=0.01, require_card=False)
    seg = Segmenter.open(segmenter, threads=threads, require_card=False) if segmenter else None
    mask_ious: list[float] = []
    per_image = []
    progress = Progress(len(ds.samples), "eval detect", "images")
    for s in ds.samples:
        img = cv2.imread(str(s.image), cv2.IMREAD_COLOR)
        progress.update()
        if img is None:
            continue
        rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        h, w = rgb.shape[:2]
        dets = det(rgb)
        pb = np.array([d.box_xyxy for d in dets]).reshape(-1, 4)
        ps = np.array([d.score for d in dets])
        gt = np.array([i.box for i in s.instances], float).reshape(-1, 4) * [w, h, w, h]
        per_image.append((pb, ps, gt))
        if seg is not None and len(gt):
            sel = ps >= conf
            if sel.any():
                iou = iou_matrix(pb[sel], gt)
                j = iou.argmax(axis=0)  # best detection for each ground truth
                ok = iou[j, np.arange(len(gt))] >= 0.5
                if ok.any():
                    masks = seg(rgb, pb[sel][j[ok]])
                    for m, inst in zip(masks, [s.instances[k] for k in np.nonzero(ok)[0]]):
                        g = np.zeros((h, w), np.uint8)
                        cv2.fillPoly(g, [np.round(inst.polygon * [w, h]).astype(np.int32)], 1)
                        g = g.astype(bool)
                        mask_ious.append(float((m & g).sum() / max((m | g).sum(), 1)))
    res = evaluate_detections(per_image, iou_thr, conf)
    res["mask_miou"] = float(np.mean(mask_ious)) if mask_ious else None
    res["mask_instances"] = len(mask_ious)
    res["skipped_label_lines"] = len(ds.problems)
    return res

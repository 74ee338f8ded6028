"""The segmenter alone: each labelled spear segmented from its own labelled box, with the image's
other labelled boxes as its neighbours, against its polygon. Keeps the detector out of the mask
figure (`eval detect --segmenter` gives the figure with detected boxes)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ys3am_edge.errors import UserError
from ys3am_edge.eval.detect import mask_iou
from ys3am_edge.progress import Progress


def eval_segment(data: str, model: Path, threads: int = 2) -> dict:
    """Mask IoU per labelled instance: mean, median, 10th percentile, and the share under 0.5."""
    from ys3am_edge.data import read_any
    from ys3am_edge.perception.segmenter import Segmenter

    ds = read_any(data)
    if not ds.n_instances:
        raise UserError(f"--data {data}: no labelled instances")
    seg = Segmenter.open(model, threads=threads, require_card=False)
    ious: list[float] = []
    unreadable = 0
    progress = Progress(len(ds.samples), "eval segment", "images")
    for s in ds.samples:
        progress.update()
        if not s.instances:
            continue
        img = cv2.imread(str(s.image), cv2.IMREAD_COLOR)
        if img is None:
            unreadable += 1
            continue
        rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        h, w = rgb.shape[:2]
        boxes = np.array([i.box for i in s.instances], float).reshape(-1, 4) * [w, h, w, h]
        ious += [mask_iou(m, inst.polygon) for m, inst in zip(seg(rgb, boxes), s.instances)]
    if not ious:
        raise UserError(f"--data {data}: not one labelled image could be read")
    a = np.array(ious)
    return {"model": str(model), "instances": len(a), "mask_miou": float(a.mean()),
            "median": float(np.median(a)), "p10": float(np.percentile(a, 10)),
            "under_0_5": float((a < 0.5).mean()), "unreadable_images": unreadable}

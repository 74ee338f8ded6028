"""Labels that tell the truth: a teacher's confident detections that no label covers become
ignore regions for the student.

The real set labels only some spears of a bunch; a detector trained on it as is learns that a
spear next to a labelled spear is background. Here a trained detector (the teacher, any ONNX
export) looks at every training image; a detection scored at least `conf` whose box no label box
explains (IoU < `iou` with every label, and less than `cover` of it inside one) is written as an
ignore region: the student gets no background loss there (`train detector --ignore FILE`), but
also no positive — a teacher's mistake costs nothing worse than an unlearnt pixel. With
`pseudo_conf`, the teacher's surest unexplained detections (score at least `pseudo_conf`) become
pseudo labels instead: trained as spears, so that a spear touching a spear is learnt as one (the
ignore regions alone only stop it being learnt as background).

No torch here: the teacher runs on ONNX Runtime.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from ys3am_edge.data import read_any
from ys3am_edge.errors import UserError
from ys3am_edge.eval.detect import intersection_matrix, iou_matrix
from ys3am_edge.progress import Progress


def unexplained(det: np.ndarray, gt: np.ndarray, iou: float = 0.3, cover: float = 0.6) -> np.ndarray:
    """Mask over detections (N,4) that no ground-truth box (M,4) explains."""
    det = np.asarray(det, float).reshape(-1, 4)
    gt = np.asarray(gt, float).reshape(-1, 4)
    if len(det) == 0 or len(gt) == 0:
        return np.ones(len(det), bool)
    inter = intersection_matrix(det, gt)
    area = np.maximum((det[:, 2] - det[:, 0]) * (det[:, 3] - det[:, 1]), 1e-9)
    inside = inter / area[:, None]
    return (iou_matrix(det, gt).max(axis=1) < iou) & (inside.max(axis=1) < cover)


def ignore_regions(data: str, model: Path, out: Path, conf: float = 0.5, iou: float = 0.3,
                   threads: int = 2, pseudo_conf: float | None = None) -> dict:
    """Write {"teacher", "conf", "regions": {image path: [[x0, y0, x1, y1] normalised]}, "pseudo":
    {...}} to `out`; "pseudo" is empty unless `pseudo_conf` is given."""
    if pseudo_conf is not None and pseudo_conf < conf:
        raise UserError(f"--pseudo-conf {pseudo_conf} is below --conf {conf}: pseudo labels are the surest detections")
    from ys3am_edge.perception.detector import Detector

    ds = read_any(data)
    if not ds.samples:
        raise UserError(f"--data {data}: no images")
    det = Detector.open(Path(model), threads=threads, conf=conf, require_card=False)
    regions: dict[str, list] = {}
    pseudo: dict[str, list] = {}
    n_det = n_ign = n_pseudo = 0
    progress = Progress(len(ds.samples), "teacher", "images")
    for s in ds.samples:
        progress.update()
        img = cv2.imread(str(s.image), cv2.IMREAD_COLOR)
        if img is None:
            continue
        h, w = img.shape[:2]
        found = det(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
        boxes = np.array([d.box_xyxy for d in found], float).reshape(-1, 4)
        gt = np.array([i.box for i in s.instances], float).reshape(-1, 4) * [w, h, w, h]
        scores = np.array([d.score for d in found], float)
        free = unexplained(boxes, gt, iou)
        sure = free & (scores >= pseudo_conf) if pseudo_conf is not None else np.zeros(len(boxes), bool)
        ignore = free & ~sure
        n_det += len(boxes)
        for table, pick in ((regions, ignore), (pseudo, sure)):
            if pick.any():
                table[str(s.image)] = np.round(boxes[pick] / [w, h, w, h], 5).tolist()
        n_ign += int(ignore.sum())
        n_pseudo += int(sure.sum())
    summary = {"teacher": str(model), "conf": conf, "iou": iou, "pseudo_conf": pseudo_conf,
               "images": len(ds.samples), "detections": n_det, "ignore_regions": n_ign,
               "images_with_regions": len(regions), "pseudo_labels": n_pseudo, "images_with_pseudo": len(pseudo)}
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({**summary, "regions": regions, "pseudo": pseudo}) + "\n")
    return summary

"""Detector recall by spear radius (and, for thin spears, by visible size) on a `sim render` output.

Usage: .venv/bin/python scripts/recall_by_radius.py MODEL.onnx CONF SIMDIR

A spear counts when at least 300 of its pixels and half of it are visible; it is found when a
detection at CONF overlaps its visible box with IoU >= 0.5. The radius is the spear's largest
(truth `radius_m`). Used for docs/perception-field.md §20 on the held-out set
`sim render --count 150 --seed 901`: the harvest loop's undetected spears are thin ones.
"""

import json
import sys
from pathlib import Path

import cv2
import numpy as np

from ys3am_edge.eval.detect import iou_matrix
from ys3am_edge.perception.detector import Detector

RADIUS_BINS_M = ((0, 0.005), (0.005, 0.0065), (0.0065, 0.008), (0.008, 0.01), (0.01, 0.03))
THIN_M = 0.0065
PIXEL_BINS = ((300, 1000), (1000, 3000), (3000, 10**9))


def main(model: str, conf: float, sim: Path) -> dict:
    det = Detector.open(model, conf=conf, require_card=False)
    rows = []
    for fj in sorted((sim / "frames").glob("*.json")):
        t = json.loads(fj.read_text())
        rgb = cv2.cvtColor(cv2.imread(str(sim / t["files"]["color"])), cv2.COLOR_BGR2RGB)
        boxes = np.array([d.box_xyxy for d in det(rgb)], float).reshape(-1, 4)
        for s in t["spears"]:
            if s["visible_pixels"] < 300 or s["visible_fraction"] < 0.5:
                continue
            hit = len(boxes) > 0 and bool(iou_matrix(np.array([s["visible_box"]], float), boxes).max() >= 0.5)
            rows.append((float(np.max(s["radius_m"])), s["visible_pixels"], hit))
    r = np.array(rows, float).reshape(-1, 3)
    out = {"model": model, "conf": conf, "spears": len(r), "by_radius_mm": {}, "thin_by_pixels": {}}
    def cell(m):
        return {"n": int(m.sum()), "recall": round(float(r[m, 2].mean()), 3) if m.any() else None}

    for lo, hi in RADIUS_BINS_M:
        out["by_radius_mm"][f"{lo * 1e3:.1f}-{hi * 1e3:.1f}"] = cell((r[:, 0] >= lo) & (r[:, 0] < hi))
    for lo, hi in PIXEL_BINS:
        out["thin_by_pixels"][f"{lo}-{hi}"] = cell((r[:, 1] >= lo) & (r[:, 1] < hi) & (r[:, 0] < THIN_M))
    return out


if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    print(json.dumps(main(sys.argv[1], float(sys.argv[2]), Path(sys.argv[3]))))

"""How often a detector fires on mother stalks in a `ys3am-edge sim render` output.

Usage: .venv/bin/python scripts/stalk_detections.py MODEL.onnx CONF SIMDIR

A detection counts as on a stalk when its box holds at least 30 stalk pixels
(frames/NNNNNN.negatives.png) and more than twice as many stalk as spear pixels. Prints one JSON
line: detections, on_stalks, stalks_hit, stalks with at least 200 stem pixels in view. Used for
docs/perception-field.md §17 on the held-out set `sim render --count 150 --seed 901`.
"""

import json
import sys
from pathlib import Path

import cv2
import numpy as np

from ys3am_edge.perception.detector import Detector


def main(model: str, conf: float, sim: Path) -> dict:
    det = Detector.open(model, conf=conf, require_card=False)
    n_det = n_stalk = n_frames = n_neg = stalks_hit = 0
    scores = []
    for fj in sorted((sim / "frames").glob("*.json")):
        t = json.loads(fj.read_text())
        f = t["files"]
        rgb = cv2.cvtColor(cv2.imread(str(sim / f["color"])), cv2.COLOR_BGR2RGB)
        neg = cv2.imread(str(sim / f["negatives"]), cv2.IMREAD_UNCHANGED)
        lab = cv2.imread(str(sim / f["labels"]), cv2.IMREAD_UNCHANGED)
        n_frames += 1
        n_neg += sum(1 for ng in t["negatives"] if ng["stem_visible_pixels"] >= 200)
        hit = set()
        for d in det(rgb):
            n_det += 1
            x0, y0, x1, y1 = (int(round(v)) for v in d.box_xyxy)
            nb, lb = neg[max(y0, 0):y1, max(x0, 0):x1], lab[max(y0, 0):y1, max(x0, 0):x1]
            pn, ps = int((nb > 0).sum()), int((lb > 0).sum())
            if pn > 2 * ps and pn >= 30:
                n_stalk += 1
                scores.append(d.score)
                hit.add(int(np.bincount(nb[nb > 0]).argmax()))
        stalks_hit += len(hit)
    return {"model": model, "conf": conf, "frames": n_frames, "detections": n_det, "on_stalks": n_stalk,
            "stalks_hit": stalks_hit, "stalks_visible_200px": n_neg,
            "score_p50": round(float(np.median(scores)), 3) if scores else None}


if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    print(json.dumps(main(sys.argv[1], float(sys.argv[2]), Path(sys.argv[3]))))

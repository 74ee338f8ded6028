"""Label corrections: false positives a person looked at, so a label-corrected precision can be
repeated by anyone.

The real set outlines only some spears of a bunch, so raw precision counts a detector's find of an
unlabelled spear as an error. `eval detect --report` writes `false-positives.json`: every false
positive at the operating point (image, box normalised to [0, 1], score) with `"verdict": null`.
A person opens `worst-false-positives.png` / the images, sets each verdict to `"spear"` (a real
spear the labels miss) or `"not_spear"`, and keeps the file (this project keeps its own in
`docs/label-corrections/`). `eval detect --corrections FILE` then counts a false positive as correct
when it overlaps (IoU >= `iou`, default 0.5) a box judged `"spear"` in the same image:

    corrected precision = (TP + FP judged spear) / detections

Recall is not changed (the missing labels are not added as ground truth: that would need the
spears no detector found too). Unreviewed false positives (verdict null) stay errors and are
counted, so a stale file shows itself.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ys3am_edge.errors import UserError

VERDICTS = ("spear", "not_spear")


def false_positive_list(run, iou: float, conf: float) -> list[dict]:
    """Every unmatched detection at `conf`, ready for review (verdict null)."""
    from ys3am_edge.eval.detect import match

    out = []
    for r in run.images:
        sel = r.scores >= conf
        boxes, scores = r.boxes[sel], r.scores[sel]
        hit = match(boxes, scores, r.gt, iou) if len(boxes) else np.zeros(0, bool)
        name = run.dataset.samples[r.sample].image.name
        for b, s in zip(boxes[~hit], scores[~hit]):
            nb = (np.asarray(b, float) / [r.width, r.height, r.width, r.height]).round(4).tolist()
            out.append({"image": name, "box": nb, "score": round(float(s), 4), "verdict": None})
    return out


def read_corrections(path: Path) -> list[dict]:
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as err:
        raise UserError(f"--corrections {path}: not a readable JSON file ({err})") from None
    items = data.get("false_positives") if isinstance(data, dict) else None
    if not isinstance(items, list):
        raise UserError(f"--corrections {path}: expected {{\"false_positives\": [{{image, box, verdict}}, ...]}}")
    for n, it in enumerate(items):
        ok = (isinstance(it, dict) and isinstance(it.get("image"), str) and isinstance(it.get("box"), list)
              and len(it["box"]) == 4 and it.get("verdict") in (*VERDICTS, None))
        if not ok:
            raise UserError(f"--corrections {path}: entry {n} needs image, box [x0, y0, x1, y1] and a verdict "
                            f"in {VERDICTS} or null")
    return items


def corrected_precision(run, corrections: list[dict], iou: float, conf: float, match_iou: float = 0.5) -> dict:
    """Precision with reviewed unlabelled spears counted as correct (see the module doc)."""
    from ys3am_edge.eval.detect import iou_matrix, match

    spears: dict[str, list] = {}
    for it in corrections:
        if it["verdict"] == "spear":
            spears.setdefault(it["image"], []).append(it["box"])
    reviewed = {(it["image"]) for it in corrections}
    tp = fp = fp_spear = fp_unreviewed = 0
    for r in run.images:
        sel = r.scores >= conf
        boxes, scores = r.boxes[sel], r.scores[sel]
        if not len(boxes):
            continue
        hit = match(boxes, scores, r.gt, iou)
        tp += int(hit.sum())
        name = run.dataset.samples[r.sample].image.name
        extra = np.array(spears.get(name, []), float).reshape(-1, 4) * [r.width, r.height, r.width, r.height]
        for b in boxes[~hit]:
            if len(extra) and iou_matrix(b[None], extra).max() >= match_iou:
                fp_spear += 1
            else:
                fp += 1
                fp_unreviewed += name not in reviewed
    n = tp + fp + fp_spear
    return {"corrected_precision": (tp + fp_spear) / n if n else None, "fp_unlabelled_spears": fp_spear,
            "fp_remaining": fp, "fp_in_unreviewed_images": fp_unreviewed, "detections": n}


def review_sheets(fp_file: Path, data: str, out_dir: Path, per_sheet: int = 24) -> list[Path]:
    """Contact sheets of every listed false positive, numbered as in the file: the detection's box
    (amber) on a crop with context, the labelled boxes of that image (magenta) where they show. What
    a person looks at to set the verdicts."""
    import cv2

    from ys3am_edge.data import read_any

    try:
        data_fps = json.loads(Path(fp_file).read_text())["false_positives"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise UserError(f"--fps {fp_file}: not a false-positives.json from eval detect --report ({err})") from None
    by_name = {s.image.name: s for s in read_any(data).samples}
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tiles, written = [], []
    tw, th = 160, 240

    def flush():
        if not tiles:
            return
        cols = 8
        rows = [tiles[i:i + cols] for i in range(0, len(tiles), cols)]
        rows[-1] = rows[-1] + [np.zeros_like(tiles[0])] * (cols - len(rows[-1]))
        path = out_dir / f"review-{len(written):02d}.png"
        cv2.imwrite(str(path), np.vstack([np.hstack(r) for r in rows]))
        written.append(path)
        tiles.clear()

    for n, fp in enumerate(data_fps):
        s = by_name.get(fp["image"])
        img = cv2.imread(str(s.image)) if s is not None else None
        tile = np.full((th, tw, 3), 40, np.uint8)
        if img is not None:
            h, w = img.shape[:2]
            x0, y0, x1, y1 = np.array(fp["box"]) * [w, h, w, h]
            for inst in s.instances:
                b = (np.array(inst.box) * [w, h, w, h]).astype(int)
                cv2.rectangle(img, tuple(b[:2]), tuple(b[2:]), (255, 0, 255), 2)
            cv2.rectangle(img, (int(x0), int(y0)), (int(x1), int(y1)), (0, 191, 255), 2)
            cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
            half = max(x1 - x0, (y1 - y0) * tw / th) * 0.8
            hx, hy = max(half, 20), max(half * th / tw, 30)
            cx0, cy0 = int(max(cx - hx, 0)), int(max(cy - hy, 0))
            crop = img[cy0:int(min(cy + hy, h)), cx0:int(min(cx + hx, w))]
            if crop.size:
                tile = cv2.resize(crop, (tw, th))
        cv2.putText(tile, f"#{n} {fp.get('score', 0):.2f}", (3, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3)
        cv2.putText(tile, f"#{n} {fp.get('score', 0):.2f}", (3, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1)
        tiles.append(tile)
        if len(tiles) == per_sheet:
            flush()
    flush()
    return written

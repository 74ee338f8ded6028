"""The detector's own boxes over the training images, as prompts for `train segmenter --prompts`.

At run time the segmenter is prompted with the detector's boxes, and in clusters they are not the
labels' boxes: a box over two spears, shifted to a neighbour, stopping above the base behind a stake,
or on a mother stalk (docs/harvest.md, eighteenth session: with the truth's boxes the shipped
segmenter makes 1.4 % false cuts, with the detector's 9.9 %). Training crops cut around jittered
label boxes never show it those. Here the configured detector (the runtime's model, confidence and
view, `Perception.from_config`) looks at every training image, and each box it keeps is written with
what it should become:

- `match` k: the box lies on label k (IoU >= `match_iou` with its box): the target is that spear's
  whole polygon, however the box cuts it;
- `spear_share`: the share of the box's pixels on any spear, read from a simulated frame's instance
  image (`frames/NNNNNN.labels.png` beside the YOLO folder; it also holds spears too hidden to be
  labelled); None for photos. A box with no match and `spear_share` below `NEGATIVE_SHARE` lies on
  no spear (a mother stalk, a weed, a pole): its target is an empty mask, so the segmenter learns to
  answer "no spear here" and the harvest gates reject it (`mask_too_small`).

A box that is neither (a photo's unlabelled spear, a partly hidden spear) is written but not trained.

A detector trained to skip mother stalks boxes few of them on its own training frames, so with
`stalk_sections` each simulated frame also gets up to that many boxes per visible stalk, cut from the
truth (`frames/NNNNNN.negatives.png`): a band of rows as tall as a spear's box, boxed around the stalk's
pixels in it (`source` "stalk"; the detector's own are "detector"). They are trained as boxes on no
spear, and never appear in another crop's context channel (at run time it holds detector boxes only).
No torch here: the detector runs on ONNX Runtime.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from ys3am_edge.data import read_any
from ys3am_edge.errors import UserError
from ys3am_edge.eval.detect import iou_matrix
from ys3am_edge.progress import Progress

NEGATIVE_SHARE = 0.05  # a box with less of its area on spears than this lies on none
STALK_BOX_PX = (60, 240)  # heights of the stalk sections: the detector's spear boxes on the harvester's
# 640 x 480 frames are 75-225 px (p10-p90)
# a band with more stalk pixels in a row holds fronds, not the stem a detector takes for a spear (a
# leaning stem's box is wide, but holds a stem's width of pixels per row: the detector boxes those)
STALK_MAX_ROW_PX = 30
STALK_MIN_PIXELS = 60  # stalk pixels in a section at least


def image_key(path: Path | str) -> str:
    """How prompts are looked up: the absolute path, so `--data` may be spelt differently."""
    return str(Path(path).resolve())


def _sim_frame_png(image: Path, kind: str) -> np.ndarray | None:
    """A simulated frame's uint16 label image of `kind` ("labels": spears, "negatives": mother
    stalks) for a YOLO image `<set>/yolo/images/NNNNNN.png`: `<set>/frames/NNNNNN.<kind>.png`; None
    for anything else (a photo)."""
    p = image.parent.parent.parent / "frames" / f"{image.stem}.{kind}.png"
    lab = cv2.imread(str(p), cv2.IMREAD_UNCHANGED) if p.is_file() else None
    return lab if lab is not None and lab.ndim == 2 else None


def sim_spear_labels(image: Path) -> np.ndarray | None:
    """A simulated frame's spear instance image (0 background, k = spear k; it also holds spears too
    hidden to be labelled), or None."""
    return _sim_frame_png(image, "labels")


def sim_negative_labels(image: Path) -> np.ndarray | None:
    """A simulated frame's mother-stalk labels (k = truth negatives[k-1]), or None."""
    return _sim_frame_png(image, "negatives")


def stalk_sections(negatives: np.ndarray, rng: np.random.Generator, per_stalk: int) -> np.ndarray:
    """Up to `per_stalk` boxes (N, 4) xyxy pixels per stalk: a band of rows (height drawn from
    STALK_BOX_PX) boxed around the stalk's pixels in it, kept when it holds STALK_MIN_PIXELS of the
    stalk and at most STALK_MAX_ROW_PX in any row."""
    out = []
    for k in np.unique(negatives[negatives > 0]):
        ys, xs = np.nonzero(negatives == k)
        if len(ys) < STALK_MIN_PIXELS:
            continue
        for _ in range(per_stalk):
            hgt = rng.uniform(*STALK_BOX_PX)
            bottom = rng.uniform(ys.min() + min(hgt, ys.max() - ys.min()), ys.max() + 1)
            band = (ys >= bottom - hgt) & (ys < bottom)
            if band.sum() < STALK_MIN_PIXELS:
                continue
            box = [xs[band].min(), ys[band].min(), xs[band].max() + 1, ys[band].max() + 1]
            rows = box[3] - box[1]
            if rows >= STALK_BOX_PX[0] / 2 and np.bincount(ys[band] - box[1]).max() <= STALK_MAX_ROW_PX:
                out.append(box)
    return np.array(out, float).reshape(-1, 4)


def box_records(boxes: np.ndarray, scores: np.ndarray | None, label_boxes: np.ndarray, hw: tuple[int, int],
                spear_labels: np.ndarray | None, match_iou: float = 0.5) -> list[dict]:
    """One record per detector box (pixels, xyxy): normalised box, score (None without `scores`),
    matched label index or -1, share of its pixels on spears (None without an instance image)."""
    h, w = hw
    boxes = np.asarray(boxes, float).reshape(-1, 4)
    label_boxes = np.asarray(label_boxes, float).reshape(-1, 4)
    iou = iou_matrix(boxes, label_boxes) if len(boxes) and len(label_boxes) else np.zeros((len(boxes), 0))
    out = []
    for i, b in enumerate(boxes):
        k = int(iou[i].argmax()) if iou.shape[1] else -1
        match = k if k >= 0 and iou[i, k] >= match_iou else -1
        share = None
        if spear_labels is not None:
            x0, y0 = int(np.clip(np.floor(b[0]), 0, w - 1)), int(np.clip(np.floor(b[1]), 0, h - 1))
            x1, y1 = int(np.clip(np.ceil(b[2]), x0 + 1, w)), int(np.clip(np.ceil(b[3]), y0 + 1, h))
            share = round(float((spear_labels[y0:y1, x0:x1] > 0).mean()), 4)
        score = None if scores is None else round(float(scores[i]), 4)
        out.append({"box": np.round(b / [w, h, w, h], 5).tolist(), "score": score, "match": match,
                    "spear_share": share, "source": "detector"})
    return out


def trainable(rec: dict) -> bool:
    """A record with a target: a matched label, or a box on no spear."""
    return rec["match"] >= 0 or (rec["spear_share"] is not None and rec["spear_share"] < NEGATIVE_SHARE)


def detector_prompts(data: str, out: Path, cfg, match_iou: float = 0.5, stalk_sections_per_stalk: int = 0,
                     seed: int = 0) -> dict:
    """Write {"detector", "conf", "view_width", "match_iou", "images": {absolute image path: [record]}}
    to `out` (records as `box_records`, then the stalk sections), the detector as `[models]` of `cfg`
    configures it; return the summary."""
    from ys3am_edge.runtime.perception import Perception

    ds = read_any(data)
    if not ds.samples:
        raise UserError(f"--data {data}: no images")
    perception = Perception.from_config(cfg.models)
    det = perception.detector
    images: dict[str, list] = {}
    counts = {"boxes": 0, "matched": 0, "on_no_spear": 0, "not_trained": 0, "stalk_sections": 0}
    rng = np.random.default_rng(seed)
    unreadable = []
    progress = Progress(len(ds.samples), "detector prompts", "images")
    for s in ds.samples:
        progress.update()
        key = image_key(s.image)
        if key in images:  # a set given twice (weighting): one detector pass
            continue
        bgr = cv2.imread(str(s.image), cv2.IMREAD_COLOR)
        if bgr is None:
            unreadable.append(str(s.image))
            continue
        h, w = bgr.shape[:2]
        found = perception.detect(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        boxes = np.array([d.box_xyxy for d in found], float).reshape(-1, 4)
        scores = np.array([d.score for d in found], float)
        gt = np.array([i.box for i in s.instances], float).reshape(-1, 4) * [w, h, w, h]
        spears = sim_spear_labels(Path(s.image))
        recs = box_records(boxes, scores, gt, (h, w), spears, match_iou)
        stalks = sim_negative_labels(Path(s.image)) if stalk_sections_per_stalk and spears is not None else None
        if stalks is not None:
            extra = [r for r in box_records(stalk_sections(stalks, rng, stalk_sections_per_stalk), None, gt,
                                            (h, w), spears, match_iou) if r["match"] < 0 and trainable(r)]
            for r in extra:
                r["source"] = "stalk"
            counts["stalk_sections"] += len(extra)
            recs += extra
        images[key] = recs
        counts["boxes"] += len(boxes)
        counts["matched"] += sum(r["match"] >= 0 for r in recs)
        counts["on_no_spear"] += sum(r["match"] < 0 and trainable(r) and r["source"] == "detector" for r in recs)
        counts["not_trained"] += sum(not trainable(r) for r in recs)
    summary = {"detector": str(det.session.path),
               "conf": det.conf, "view_width": det.view_width, "match_iou": match_iou,
               "images": len(images), **counts, "unreadable": len(unreadable)}
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(out.suffix + ".tmp")
    tmp.write_text(json.dumps({**summary, "unreadable_images": unreadable, "images": images}) + "\n")
    tmp.replace(out)
    return summary


def read_prompts(path: Path | str) -> dict[str, list]:
    """The records by image key from a `train prompts` file; a clear error for anything else."""
    try:
        data = json.loads(Path(path).read_text())
        images = data["images"]
        for recs in images.values():
            for r in recs:
                if len(r["box"]) != 4 or "match" not in r or "spear_share" not in r:
                    raise KeyError("box/match/spear_share")
    except (OSError, json.JSONDecodeError, KeyError, TypeError, AttributeError) as err:
        raise UserError(f"--prompts {path}: not a `train prompts` file ({err})") from None
    return images

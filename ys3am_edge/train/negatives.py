"""Explicit negatives for detector training: the simulator's mother stalks as boxes.

A mother stalk (last year's fern-like plant) is the detector's main false alarm in the field and the
cause of half or more of the false cut targets measured in `eval harvest`. Left unlabelled it is ordinary
background, and focal loss spends little on it once most background is easy. The simulator knows
each stalk's pixels (`frames/NNNNNN.negatives.png`), so training can weight the background loss on
them (`train detector --negatives FILE --negative-weight W`).

A tall or leaning stalk's bounding box would cover much soil, so each stalk is cut into horizontal
strips (`strip` rows) and each strip becomes the box of the stalk's pixels in it: a chain of small
boxes that follows the stalk and passes through the same flips, zooms and mosaics as the labels.

Needs no torch (numpy and OpenCV only).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from ys3am_edge.data import read_any
from ys3am_edge.errors import UserError
from ys3am_edge.progress import Progress
from ys3am_edge.sim.paste import GENERATOR as PASTE_GENERATOR

STRIP_PX = 16  # two detector cells (stride 8): fine enough to follow a leaning stalk
MIN_PIXELS = 8  # a strip with fewer stalk pixels is noise at the edge of a frond


def negative_strips(negatives: np.ndarray, strip: int = STRIP_PX, min_pixels: int = MIN_PIXELS) -> np.ndarray:
    """Boxes (N, 4) xyxy in pixels, x1/y1 exclusive, one per (stalk, strip of rows) holding at least
    `min_pixels` of its pixels, in the order (stalk label, strip)."""
    ys, xs = np.nonzero(negatives)
    if len(ys) == 0:
        return np.zeros((0, 4), np.float32)
    key = negatives[ys, xs].astype(np.int64) * (negatives.shape[0] // strip + 1) + ys // strip
    uniq, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    x0 = np.full(len(uniq), np.iinfo(np.int64).max)
    y0 = x0.copy()
    x1 = np.full(len(uniq), -1)
    y1 = x1.copy()
    np.minimum.at(x0, inv, xs)
    np.minimum.at(y0, inv, ys)
    np.maximum.at(x1, inv, xs)
    np.maximum.at(y1, inv, ys)
    ok = counts >= min_pixels
    return np.stack([x0, y0, x1 + 1, y1 + 1], axis=1)[ok].astype(np.float32)


def _negatives_file(image: Path, paste_frames: dict) -> Path | None:
    """The negatives PNG of a dataset image: a `sim render` output's yolo/images/NNNNNN.png maps to
    frames/NNNNNN.negatives.png; a `sim paste` output's image to its simulated frame's negatives.
    `paste_frames` caches, per dataset folder, image name -> that PNG ({} for other folders)."""
    frames = image.parent.parent.parent / "frames"
    if image.parent.name == "images" and image.parent.parent.name == "yolo" and frames.is_dir():
        return frames / f"{image.stem}.negatives.png"
    root = image.parent.parent
    if root not in paste_frames:
        paste_frames[root] = _paste_negatives(root / "manifest.json")
    return paste_frames[root].get(image.name)


def _paste_negatives(manifest: Path) -> dict[str, Path]:
    """Image name -> its simulated frame's negatives PNG, from a `sim paste` manifest; {} when the
    folder has no such manifest (a real data set)."""
    if not manifest.is_file():
        return {}
    try:
        m = json.loads(manifest.read_text())
    except (OSError, ValueError) as err:
        raise UserError(f"{manifest}: not a readable JSON file ({err})") from None
    if not isinstance(m, dict) or m.get("generator") != PASTE_GENERATOR:
        return {}
    sim = Path(m["sim"])
    return {Path(r["image"]).name: sim / r["sim_frame"].replace(".color.png", ".negatives.png")
            for r in m.get("images", [])}


def collect_negatives(data: str, out: Path, strip: int = STRIP_PX) -> dict:
    """Write {"negatives": {image: [[x0, y0, x1, y1], ...] normalised}} for every image of `data`
    (the same --data spec as `train detector`, so the keys match) that has simulator negatives.
    Images of real data sets have none and are skipped."""
    ds = read_any(data)
    boxes: dict[str, list] = {}
    paste_frames: dict = {}
    n_boxes = n_frames = 0
    prog = Progress(len(ds.samples), "negatives", "images")
    for s in ds.samples:
        prog.update()
        f = _negatives_file(Path(s.image), paste_frames)
        if f is None or not f.is_file():
            continue
        neg = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        if neg is None or neg.ndim != 2:
            raise UserError(f"{f}: not a single-channel label image")
        n_frames += 1
        b = negative_strips(neg, strip)
        if len(b):
            h, w = neg.shape
            boxes[str(s.image)] = np.round(b / [w, h, w, h], 5).tolist()
            n_boxes += len(b)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(out.suffix + ".tmp")
    summary = {"images": len(ds.samples), "simulated_frames": n_frames, "with_negatives": len(boxes),
               "boxes": n_boxes, "strip_px": strip}
    tmp.write_text(json.dumps({"source": "simulator mother stalks (frames/*.negatives.png)", **summary,
                               "negatives": boxes}) + "\n")
    tmp.replace(out)
    return {"out": str(out), **summary}


def read_negatives(path: str) -> dict:
    """{image: [[x0, y0, x1, y1], ...]} (normalised) from `collect_negatives`' file; {} for ""."""
    if not path:
        return {}
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as err:
        raise UserError(f"--negatives {path}: not a readable JSON file ({err})") from None
    if not isinstance(data, dict) or not isinstance(data.get("negatives"), dict):
        raise UserError(f"--negatives {path}: expected {{\"negatives\": {{image: [[x0, y0, x1, y1], ...]}}}} "
                        "(write it with `ys3am-edge train negatives`)")
    return data["negatives"]

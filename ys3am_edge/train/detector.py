"""Training of the YS3AM-lite detector: any YOLO-seg / COCO data (ys3am_edge.data), FCOS-style
targets at stride 8, focal + GIoU loss, seeded, checkpointed every epoch, resumable.

`train_detector(data, out, epochs, ...)` writes out/last.pt (resume point), out/best.pt,
out/train.log (one JSON line per epoch) and out/report.json (validation at the end).
"""

from __future__ import annotations

import json
import math
import random
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from ys3am_edge.data import Dataset, Sample, read_any, split_by_blocks
from ys3am_edge.errors import UserError
from ys3am_edge.perception.postprocess import Letterbox, decode, letterbox
from ys3am_edge.progress import Progress
from ys3am_edge.train.checkpoint import resume_state, save_atomic
from ys3am_edge.train.model import ExportHead, YS3AMLite, build_detector, load_head_weights
from ys3am_edge.train.negatives import read_negatives
from ys3am_edge.train.prefetch import prefetch


@dataclass
class TrainConfig:
    size: int = 320
    epochs: int = 10
    batch: int = 16
    lr: float = 2e-3
    width: float = 1.0
    seed: int = 0
    val_fraction: float = 0.1
    threads: int = 2
    max_steps: int = 0  # stop after this many steps in total (0: no limit); for smoke tests
    init: str = ""  # a checkpoint (best.pt / last.pt) whose weights start this run (fine-tuning)
    act: str = "hardswish"  # or "relu6", the int8-friendly variant
    arch: str = "lite0"  # "lite0": pretrained EfficientNet-Lite0 backbone; "lite": YS3AM-lite from scratch
    depth: int = 3  # lite0: backbone to stride 32 (3) or 16 (2: same speed on this CPU, a quarter of the weights)
    freeze_blocks: int = 3  # lite0: the stem and this many first blocks (strides 2 and 4) stay frozen
    backbone_lr: float = 0.3  # lite0: the backbone's learning rate as a fraction of --lr
    mosaic: float = 0.3  # probability of a 2x2 mosaic (four images at half scale: far, small spears)
    scale: tuple = (0.6, 1.4)  # random zoom range (with random shift)
    view_width: int = 0  # train also for the runtime's `models.detector_view_width_px` (0: the single pass;
    #                      the input size: the single pass at its own scale, mildly zoomed, for view_prob)
    view_prob: float = 0.5  # share of the non-mosaic samples drawn at that view's scale
    ignore: str = ""  # JSON from `train ignore-regions`: "regions" get no loss, "pseudo" boxes are positives
    negatives: str = ""  # JSON from `train negatives`: the simulator's mother stalks, background weighted more
    negative_weight: float = 4.0  # the background loss on a negative's cells, times (with --negatives)
    stalk_class: bool = False  # a second head class, mother_stalk, trained on the negatives (with --negatives)
    mask_assign: bool = False  # a label's positive cells are those its polygon touches (see build_targets)


def _hsv_flip(rgb: np.ndarray, boxes: np.ndarray, rng: random.Random, idmap: np.ndarray | None = None):
    """Random horizontal flip (of the boxes and the label map too) and HSV jitter."""
    h, w = rgb.shape[:2]
    if rng.random() < 0.5:
        rgb = rgb[:, ::-1].copy()
        boxes = boxes.copy()
        boxes[:, [0, 2]] = w - boxes[:, [2, 0]]
        idmap = None if idmap is None else idmap[:, ::-1].copy()
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV).astype(np.float32)
    hsv[..., 0] = (hsv[..., 0] + rng.uniform(-6, 6)) % 180
    hsv[..., 1:] *= [rng.uniform(0.6, 1.4), rng.uniform(0.5, 1.5)]
    return cv2.cvtColor(np.clip(hsv, 0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB), boxes, idmap


def _read(sample: Sample):
    img = cv2.imread(str(sample.image), cv2.IMREAD_COLOR)
    return None if img is None else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


MAX_MAP_LABELS = 255  # labels per image in a label map (a mosaic adds 256 per quadrant to stay apart)


def label_map(sample: Sample, h: int, w: int) -> np.ndarray:
    """uint16 (h, w): label k's polygon filled with k + 1 (0: no label), in list order; the first
    MAX_MAP_LABELS labels only."""
    m = np.zeros((h, w), np.uint16)
    for k, inst in enumerate(sample.instances[:MAX_MAP_LABELS]):
        pts = np.round(np.asarray(inst.polygon) * [w, h]).astype(np.int32)
        cv2.fillPoly(m, [pts], k + 1)
    return m


def _letterbox_map(idmap: np.ndarray, lb: Letterbox) -> np.ndarray:
    """A label map placed where `letterbox` put the image (`lb`: its scale and padding; nearest, 0
    outside) on the square training canvas."""
    h, w = idmap.shape
    nw, nh = int(round(w * lb.scale)), int(round(h * lb.scale))
    px, py = int(lb.pad_x), int(lb.pad_y)
    out = np.zeros((lb.size, lb.size), np.uint16)
    out[py:py + nh, px:px + nw] = cv2.resize(idmap, (nw, nh), interpolation=cv2.INTER_NEAREST)
    return out


def _one(sample: Sample, size: int, rng: random.Random, augment: bool, ignore: TeacherLabels,
         view_width: int = 0, with_map: bool = False):
    """One letterboxed uint8 image (size x size x 3), its boxes (labels, then the teacher's pseudo
    labels), ignore boxes, negative boxes and, for an image with no negatives (a real photo: nobody
    marked its stalks), the whole image as a box where a stalk is unknown, in its pixels; then, with
    `with_map`, the labels' polygons as a `label_map` in the same pixels (else None).
    With `view_width`, the canvas is as large as the runtime's tiled view scales the image
    (`Tiles.plan`: its width to `view_width`), so that a crop of it is what one tile sees."""
    rgb = _read(sample)
    if rgb is None:
        return None
    h, w = rgb.shape[:2]
    if view_width:
        size = view_canvas(h, w, view_width)
    key = str(sample.image)
    boxes = np.array([i.box for i in sample.instances] + ignore.pseudo.get(key, []), np.float32).reshape(-1, 4)
    boxes = boxes * [w, h, w, h]
    ign = np.array(ignore.regions.get(key, []), np.float32).reshape(-1, 4) * [w, h, w, h]
    neg = np.array(ignore.negatives.get(key, []), np.float32).reshape(-1, 4) * [w, h, w, h]
    unknown = np.zeros((0, 4), np.float32) if key in ignore.negatives else np.array([[0, 0, w, h]], np.float32)
    ends = np.cumsum([len(boxes), len(ign), len(neg)])
    allb = np.concatenate([boxes, ign, neg, unknown])
    idmap = label_map(sample, h, w) if with_map else None
    if augment:
        rgb, allb, idmap = _hsv_flip(rgb, allb, rng, idmap)
    x, lb = letterbox(rgb, size)
    img = (x[0].transpose(1, 2, 0) * 255).round().astype(np.uint8)
    allb = allb * lb.scale + [lb.pad_x, lb.pad_y, lb.pad_x, lb.pad_y]
    return (img, *np.split(allb, ends), None if idmap is None else _letterbox_map(idmap, lb))


def _load(samples: list[Sample], j: int, cfg: TrainConfig, rng: random.Random, augment: bool,
          ignore: TeacherLabels):
    """The training view of sample j: zoomed, sometimes a mosaic of it and three random others.
    Returns (CHW float32 in [0, 1], boxes (K,4), ignore boxes (M,4), negative boxes (L,4), boxes
    where a stalk is unknown (U,4)) in input pixels, and with `cfg.mask_assign` the label map
    (size x size uint16, see `label_map`; mosaic quadrant q's labels offset by 256 q), else None; or
    None for an unreadable image."""
    size = cfg.size
    with_map = cfg.mask_assign
    if augment and cfg.mosaic > 0 and rng.random() < cfg.mosaic and size % 2 == 0:
        half = size // 2
        canvas = np.full((size, size, 3), 114, np.uint8)
        idcanvas = np.zeros((size, size), np.uint16) if with_map else None
        boxes, ign, neg, unk = [], [], [], []
        picks = [j] + [rng.randrange(len(samples)) for _ in range(3)]
        for q, (k, (oy, ox)) in enumerate(zip(picks, ((0, 0), (0, half), (half, 0), (half, half)))):
            got = _one(samples[k], half, rng, True, ignore, with_map=with_map)
            if got is None:
                continue
            img, (b, g, ng, u), cut, idm = _zoom(got[0], got[1:5], rng, 0.8, 1.2, idmap=got[5])
            canvas[oy:oy + half, ox:ox + half] = img
            if idcanvas is not None:
                idcanvas[oy:oy + half, ox:ox + half] = np.where(idm > 0, idm + 256 * q, 0)
            off = np.array([ox, oy, ox, oy], np.float32)
            boxes.append(b + off)
            ign += [g + off, cut + off]
            neg.append(ng + off)
            unk.append(u + off)
        return (canvas.transpose(2, 0, 1).astype(np.float32) / 255.0, _cat(boxes), _cat(ign), _cat(neg), _cat(unk),
                idcanvas)
    # a view as wide as the input (a single-pass model trained for its own scale) still draws the
    # view's samples: the frame at the runtime's one scale, only mildly zoomed
    view = augment and cfg.view_width >= size and rng.random() < cfg.view_prob
    got = _one(samples[j], size, rng, augment, ignore, cfg.view_width if view else 0, with_map=with_map)
    if got is None:
        return None
    img, b, g, ng, u, idm = got
    if augment:
        # at the tiled view's scale only a mild zoom: the tile sees the frame at one scale
        lo, hi = (0.85, 1.15) if view else cfg.scale
        img, (b, g, ng, u), cut, idm = _zoom(img, (b, g, ng, u), rng, lo, hi, out=size, idmap=idm)
        g = np.concatenate([g, cut])
    return img.transpose(2, 0, 1).astype(np.float32) / 255.0, b, g, ng, u, idm


def _cat(parts: list[np.ndarray]) -> np.ndarray:
    return np.concatenate(parts) if parts else np.zeros((0, 4), np.float32)


def view_canvas(h: int, w: int, view_width: int) -> int:
    """The square letterbox canvas at which an h x w image has the tiled view's scale (view_width / w)."""
    return int(round(view_width * max(h, w) / w))


def _zoom(img, groups, rng, lo, hi, out: int | None = None, idmap: np.ndarray | None = None):
    """Random scale about a random point into an `out`-pixel square (default: the image's size; a
    smaller one is a random crop), grey 114 outside. `groups` holds the labelled boxes and
    then region boxes (ignore, negatives); returns the image, each group clipped to it (a region
    kept while 5 % of it is in view, a label while 60 %), and the labelled boxes mostly cut off,
    which become ignore boxes: a spear with only a sliver in view is neither a positive nor a
    negative; and the label map moved the same way (nearest, 0 outside; None without one)."""
    size = out or img.shape[0]
    s = rng.uniform(lo, hi)
    d = size - img.shape[0] * s  # the shift range that keeps the view on the image
    tx = rng.uniform(min(0.0, d), max(0.0, d))
    ty = rng.uniform(min(0.0, d), max(0.0, d))
    m = np.array([[s, 0, tx], [0, s, ty]], np.float32)
    view = cv2.warpAffine(img, m, (size, size), flags=cv2.INTER_LINEAR, borderValue=(114, 114, 114))
    if idmap is not None:
        idmap = cv2.warpAffine(idmap, m, (size, size), flags=cv2.INTER_NEAREST, borderValue=0)
    kept_groups, cut = [], np.zeros((0, 4), np.float32)
    for i, g in enumerate(groups):
        b = g.reshape(-1, 4) * s + [tx, ty, tx, ty]
        c = np.clip(b, 0, size).astype(np.float32)
        area = np.maximum(b[:, 2] - b[:, 0], 1e-6) * np.maximum(b[:, 3] - b[:, 1], 1e-6)
        kept = (c[:, 2] - c[:, 0]) * (c[:, 3] - c[:, 1]) / area
        if i == 0:
            ok = (kept > 0.6) & (c[:, 2] - c[:, 0] >= 2) & (c[:, 3] - c[:, 1] >= 2)
            kept_groups.append(c[ok])
            cut = c[~ok & (kept > 0.05)]
        else:
            kept_groups.append(c[kept > 0.05])
    return view, tuple(kept_groups), cut, idmap


def build_targets(boxes: list[np.ndarray], size: int, stride: int = YS3AMLite.STRIDE,
                  ignore: list[np.ndarray] | None = None, negatives: list[np.ndarray] | None = None,
                  negative_weight: float = 1.0, stalk_class: bool = False,
                  stalk_unknown: list[np.ndarray] | None = None, idmaps: list | None = None):
    """Per image: cls target (C, H*W) in {0,1}, the GT box (H*W,4) of each positive cell, and the
    classification weight (C, H*W). C is 1 (spear), or 2 with `stalk_class` (spear, mother stalk).

    Spear channel: weight 0 on non-positive cells whose centre lies in an ignore box (an unlabelled
    spear a teacher found, a spear cut off by the crop), `negative_weight` on those in a negative box
    (a mother stalk the simulator knows; it overrides an ignore box: the truth knows better than a
    teacher), else 1. Stalk channel: the negative boxes are its positives, assigned like spears;
    weight 0 where a stalk is unknown (`stalk_unknown`: real photos), else 1. A cell is positive when
    its centre lies inside a box and near its centre (1.5 strides, or 40 % of the box's extent if
    larger); overlapping boxes go to the smaller one; a cell positive for both regresses the spear.

    With `idmaps` (per image a `label_map` in input pixels, or None): a label found in the map is
    positive only on the cells its pixels touch (within the rule above), a cell touched by several
    going to the one with most pixels in it; the cells the box rule alone made positive get no loss
    (they lie on soil or on a neighbouring spear: in a cluster the box rule trains a cell on one
    spear to report another). A label with no pixels in the map (a teacher's pseudo label) keeps
    the box rule."""
    g = size // stride
    c = (np.arange(g) + 0.5) * stride
    gx, gy = np.meshgrid(c, c)
    gx, gy = gx.reshape(-1), gy.reshape(-1)
    nc = 2 if stalk_class else 1
    cls_t = np.zeros((len(boxes), nc, g * g), np.float32)
    box_t = np.zeros((len(boxes), g * g, 4), np.float32)
    weight = np.ones((len(boxes), nc, g * g), np.float32)
    for i, ig in enumerate(ignore or []):
        if len(ig):
            weight[i, 0, _cells_in(gx, gy, ig)] = 0.0
    for i, ng in enumerate(negatives or []):
        if len(ng):
            weight[i, 0, _cells_in(gx, gy, ng)] = negative_weight
    if stalk_class:
        for i, u in enumerate(stalk_unknown or []):
            if len(u):
                weight[i, 1, _cells_in(gx, gy, u)] = 0.0
        for i, ng in enumerate(negatives or []):
            _assign(cls_t[i, 1], box_t[i], ng, gx, gy, stride)
    for i, b in enumerate(boxes):
        m = idmaps[i] if idmaps is not None else None
        if m is None or len(b) == 0:
            _assign(cls_t[i, 0], box_t[i], b, gx, gy, stride)
            continue
        by_box = np.zeros(g * g, np.float32)
        _assign(by_box, np.zeros_like(box_t[i]), b, gx, gy, stride)
        _assign(cls_t[i, 0], box_t[i], b, gx, gy, stride, pixels=cell_pixels(m, b, stride))
        weight[i, 0, (by_box > 0) & (cls_t[i, 0] == 0)] = 0.0
    weight[cls_t > 0] = 1.0
    return torch.from_numpy(cls_t), torch.from_numpy(box_t), torch.from_numpy(weight)


def cell_pixels(idmap: np.ndarray, b: np.ndarray, stride: int) -> np.ndarray | None:
    """(cells, K): how many of box k's label pixels fall in each stride cell of a square label
    map; box k's label is the map value whose pixel bounding box overlaps box k most (IoU >= 0.5),
    and a box with none (no polygon in the map) has a column of -1. None when no box has one."""
    g = idmap.shape[0] // stride
    ys, xs = np.nonzero(idmap[:g * stride, :g * stride])
    if len(ys) == 0:
        return None
    vals = idmap[ys, xs].astype(np.int64)
    ids, inv = np.unique(vals, return_inverse=True)
    lo_x = np.full(len(ids), np.inf)
    lo_y = np.full(len(ids), np.inf)
    hi_x = np.full(len(ids), -np.inf)
    hi_y = np.full(len(ids), -np.inf)
    np.minimum.at(lo_x, inv, xs)
    np.minimum.at(lo_y, inv, ys)
    np.maximum.at(hi_x, inv, xs + 1)
    np.maximum.at(hi_y, inv, ys + 1)
    from ys3am_edge.eval.detect import iou_matrix
    iou = iou_matrix(np.asarray(b, float), np.stack([lo_x, lo_y, hi_x, hi_y], axis=1))
    label_of = np.full(len(ids), -1)
    for k in np.argsort(-iou.max(axis=1)):  # greedy, surest first: one label per box
        v = int(np.argmax(np.where(label_of < 0, iou[k], -1.0)))
        if iou[k, v] >= 0.5 and label_of[v] < 0:
            label_of[v] = k
    if (label_of < 0).all():
        return None
    counts = np.zeros((g * g, len(b)), np.float32)
    own = label_of[inv]
    sel = own >= 0
    np.add.at(counts, ((ys[sel] // stride) * g + xs[sel] // stride, own[sel]), 1.0)
    counts[:, np.setdiff1d(np.arange(len(b)), label_of[label_of >= 0])] = -1.0
    return counts


def _assign(cls_t: np.ndarray, box_t: np.ndarray, b: np.ndarray, gx: np.ndarray, gy: np.ndarray,
            stride: int, pixels: np.ndarray | None = None) -> None:
    """Mark the positive cells of boxes `b` in `cls_t` (H*W,) and write their boxes into `box_t`.
    `pixels` (cells, K), from `cell_pixels`: a box with a label in the map takes only cells with
    its pixels (a column of -1: the box rule) and wins a shared cell by its pixel count."""
    if len(b) == 0:
        return
    cx, cy = (b[:, 0] + b[:, 2]) / 2, (b[:, 1] + b[:, 3]) / 2
    w, h = b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]
    inside = (gx[:, None] > b[:, 0]) & (gx[:, None] < b[:, 2]) & (gy[:, None] > b[:, 1]) & (gy[:, None] < b[:, 3])
    near = (np.abs(gx[:, None] - cx) < np.maximum(1.5 * stride, 0.4 * w)) & \
        (np.abs(gy[:, None] - cy) < np.maximum(1.5 * stride, 0.4 * h))
    ok = inside & near
    if pixels is not None:
        ok &= (pixels != 0)
        # a label none of whose near cells it touches: its cells with most of its pixels
        for j in np.nonzero(~ok.any(axis=0) & (pixels.max(axis=0) > 0))[0]:
            ok[pixels[:, j] == pixels[:, j].max(), j] = True
    # Very thin boxes may hold no cell centre: take the nearest cell to their centre instead.
    for j in np.nonzero(~ok.any(axis=0))[0]:
        ok[np.argmin((gx - cx[j]) ** 2 + (gy - cy[j]) ** 2), j] = True
    area = (w * h)[None, :]
    if pixels is not None:  # most pixels first, then the smaller box (areas are below 1e6 px)
        area = area - 1e6 * np.maximum(pixels, 0)
    area = np.where(ok, area, np.inf)
    best = np.argmin(area, axis=1)
    pos = np.isfinite(area[np.arange(len(gx)), best])
    if pixels is not None:
        # a label that lost every cell to its neighbours takes back its surest one from a label that
        # keeps others (a thin spear across a thick one must still be learnt)
        owned = np.bincount(best[pos], minlength=len(b))
        for j in np.nonzero(owned == 0)[0]:
            free = ok[:, j] & (owned[best] > 1)
            if free.any():
                c = int(np.argmax(np.where(free, np.maximum(pixels[:, j], 0), -1.0)))
                owned[best[c]] -= 1
                best[c], owned[j] = j, 1
    cls_t[pos] = 1.0
    box_t[pos] = b[best[pos]]


def _cells_in(gx: np.ndarray, gy: np.ndarray, b: np.ndarray) -> np.ndarray:
    return ((gx[:, None] >= b[:, 0]) & (gx[:, None] <= b[:, 2]) &
            (gy[:, None] >= b[:, 1]) & (gy[:, None] <= b[:, 3])).any(axis=1)


def _giou(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    ix0, iy0 = torch.maximum(pred[:, 0], gt[:, 0]), torch.maximum(pred[:, 1], gt[:, 1])
    ix1, iy1 = torch.minimum(pred[:, 2], gt[:, 2]), torch.minimum(pred[:, 3], gt[:, 3])
    inter = (ix1 - ix0).clamp(min=0) * (iy1 - iy0).clamp(min=0)
    ap = (pred[:, 2] - pred[:, 0]) * (pred[:, 3] - pred[:, 1])
    ag = (gt[:, 2] - gt[:, 0]) * (gt[:, 3] - gt[:, 1])
    union = ap + ag - inter + 1e-6
    iou = inter / union
    ex0, ey0 = torch.minimum(pred[:, 0], gt[:, 0]), torch.minimum(pred[:, 1], gt[:, 1])
    ex1, ey1 = torch.maximum(pred[:, 2], gt[:, 2]), torch.maximum(pred[:, 3], gt[:, 3])
    enc = (ex1 - ex0) * (ey1 - ey0) + 1e-6
    return iou - (enc - union) / enc


STALK_BOX_WEIGHT = 0.25  # a stalk box only has to say where the stalk is; a spear's box is cut from


def detector_loss(logits, ltrb, cls_t, box_t, weight=None, stride: int = YS3AMLite.STRIDE):
    """Focal classification loss, each class normalised by its own positives (a frame holds tens of
    stalk strips and a few spears: stalks must not drown the spears), plus GIoU on positive cells'
    boxes (spear cells, and stalk-only cells at STALK_BOX_WEIGHT)."""
    n, c, h, w = logits.shape
    lg = logits.reshape(n, c, -1)  # cls_t and weight: (N, C, H*W), as build_targets gives them
    p = torch.sigmoid(lg)
    ce = F.binary_cross_entropy_with_logits(lg, cls_t, reduction="none")
    pt = p * cls_t + (1 - p) * (1 - cls_t)
    focal = ce * (1 - pt) ** 2 * (0.25 * cls_t + 0.75 * (1 - cls_t))
    if weight is not None:
        focal = focal * weight
    npos = cls_t.sum(dim=(0, 2)).clamp(min=1.0)
    loss_cls = (focal.sum(dim=(0, 2)) / npos).sum()
    spear = cls_t[:, 0] > 0
    pos = cls_t.amax(dim=1) > 0
    if pos.any():
        cy = (torch.arange(h, dtype=logits.dtype) + 0.5) * stride
        gy, gx = torch.meshgrid(cy, (torch.arange(w, dtype=logits.dtype) + 0.5) * stride, indexing="ij")
        gx, gy = gx.reshape(-1).expand(n, -1)[pos], gy.reshape(-1).expand(n, -1)[pos]
        d = ltrb.reshape(n, 4, -1).permute(0, 2, 1)[pos]
        pred = torch.stack([gx - d[:, 0], gy - d[:, 1], gx + d[:, 2], gy + d[:, 3]], dim=1)
        err = 1 - _giou(pred, box_t[pos])
        is_spear = spear[pos]
        loss_box = err[is_spear].mean() if is_spear.any() else err.sum() * 0
        if (~is_spear).any():
            loss_box = loss_box + STALK_BOX_WEIGHT * err[~is_spear].mean()
    else:
        loss_box = logits.sum() * 0
    return loss_cls + 2.0 * loss_box, float(loss_cls.detach()), float(loss_box.detach())


def _batches(samples, cfg: TrainConfig, rng: random.Random, augment: bool, ignore: TeacherLabels | None = None):
    order = list(range(len(samples)))
    if augment:
        rng.shuffle(order)
    for i in range(0, len(order), cfg.batch):
        got = [g for j in order[i:i + cfg.batch]
               if (g := _load(samples, j, cfg, rng, augment, ignore or TeacherLabels())) is not None]
        if got:
            x, *groups = zip(*got)
            yield (torch.from_numpy(np.stack(x)), *map(list, groups))


@dataclass
class TeacherLabels:
    """What is added to a data set's labels, per image path (normalised xyxy boxes): a teacher's
    `regions` get no loss at all, its `pseudo` boxes are trained as spears (the teacher was sure of
    them); `negatives` (the simulator's mother stalks) weight the background loss."""

    regions: dict = field(default_factory=dict)
    pseudo: dict = field(default_factory=dict)
    negatives: dict = field(default_factory=dict)


def read_ignore(path: str) -> TeacherLabels:
    """The teacher's labels written by `train ignore-regions` (see `TeacherLabels`)."""
    if not path:
        return TeacherLabels()
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as err:
        raise UserError(f"--ignore {path}: not a readable JSON file ({err})") from None
    if (not isinstance(data, dict) or not isinstance(data.get("regions"), dict)
            or not isinstance(data.get("pseudo", {}), dict)):
        raise UserError(f"--ignore {path}: expected {{\"regions\": {{image: [[x0, y0, x1, y1], ...]}}, "
                        "\"pseudo\": {...} (optional)}")
    return TeacherLabels(data["regions"], data.get("pseudo", {}))


@torch.no_grad()
def predict(model: YS3AMLite, x: torch.Tensor, conf: float = 0.05) -> list:
    head = ExportHead(model)
    out = head(x).numpy()
    return [decode(out[i:i + 1], conf=conf, iou=0.5) for i in range(len(out))]


def train_detector(data: str, out: Path, cfg: TrainConfig, resume: bool = True) -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    rng = random.Random(cfg.seed)
    ds: Dataset = read_any(data)
    if not ds.samples:
        raise UserError(f"--data {data}: no images")
    train, val = split_by_blocks(ds.samples, cfg.val_fraction, seed=cfg.seed)
    ignore = read_ignore(cfg.ignore)
    ignore.negatives = read_negatives(cfg.negatives)
    if cfg.negatives and not any(str(s.image) in ignore.negatives for s in ds.samples):
        raise UserError(f"--negatives {cfg.negatives}: names no image of --data {data} (write it with "
                        "`ys3am-edge train negatives` from the same --data)")
    if cfg.stalk_class and not cfg.negatives:
        raise UserError("--stalk-class needs --negatives (the simulator's mother stalks are its labels)")
    model = build_detector(cfg.arch, cfg.width, act=cfg.act, pretrained=not cfg.init, depth=cfg.depth,
                           num_classes=num_classes(asdict(cfg)))
    if cfg.init:
        try:
            load_head_weights(model, torch.load(cfg.init, map_location="cpu", weights_only=False)["model"])
        except (OSError, KeyError, RuntimeError) as err:
            raise UserError(f"--init {cfg.init}: not a detector checkpoint of this width ({err})") from None
    frozen = _freeze(model, cfg)
    opt = torch.optim.AdamW(_param_groups(model, cfg), lr=cfg.lr, weight_decay=1e-4)
    steps_per_epoch = math.ceil(len(train) / cfg.batch)
    total = cfg.epochs * steps_per_epoch
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=[g["lr"] for g in opt.param_groups],
                                                total_steps=max(total, 1), pct_start=0.1)
    start_epoch, step, best = 0, 0, -1.0
    last = out / "last.pt"
    ck = resume_state(last, asdict(cfg)) if resume else None
    if ck is not None:
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        sched.load_state_dict(ck["sched"])
        start_epoch, step, best = ck["epoch"] + 1, ck["step"], ck["best"]
        rng.setstate(ck["rng"])
    log = open(out / "train.log", "a")
    progress = Progress(max(total - step, 1), "training detector", "steps")
    model = model.to(memory_format=torch.channels_last)
    for epoch in range(start_epoch, cfg.epochs):
        model.train()
        for m in frozen:
            m.eval()  # frozen layers keep their ImageNet batch statistics
        t0, losses = time.time(), []
        for x, boxes, ign, neg, unk, idm in prefetch(_batches(train, cfg, rng, augment=True, ignore=ignore)):
            cls_t, box_t, weight = build_targets(boxes, cfg.size, ignore=ign, negatives=neg,
                                                 negative_weight=cfg.negative_weight,
                                                 stalk_class=cfg.stalk_class, stalk_unknown=unk, idmaps=idm)
            logits, ltrb = model(x.contiguous(memory_format=torch.channels_last))
            loss, lc, lb = detector_loss(logits, ltrb, cls_t, box_t, weight)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            opt.step()
            if step < total:
                sched.step()
            step += 1
            losses.append((float(loss.detach()), lc, lb))
            progress.update()
            if cfg.max_steps and step >= cfg.max_steps:
                break
        mean = np.mean(losses, axis=0) if losses else np.zeros(3)
        v = validate(model, val, cfg, ignore=ignore) if val else {"f1": 0.0, "precision": 0.0, "recall": 0.0}
        rec = {"epoch": epoch, "step": step, "loss": float(mean[0]), "loss_cls": float(mean[1]),
               "loss_box": float(mean[2]), "val_p": round(v["precision"], 4), "val_r": round(v["recall"], 4),
               "val_f1": round(v["f1"], 4), "seconds": round(time.time() - t0, 1)}
        log.write(json.dumps(rec) + "\n")
        log.flush()
        state = {"model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(), "epoch": epoch,
                 "step": step, "best": max(best, rec["val_f1"]), "rng": rng.getstate(), "config": asdict(cfg)}
        save_atomic(state, last)
        if rec["val_f1"] > best:  # best by validation F1 at conf 0.5 (IoU 0.5)
            best = rec["val_f1"]
            torch.save({"model": model.state_dict(), "config": asdict(cfg)}, out / "best.pt")
        if cfg.max_steps and step >= cfg.max_steps:
            break
    log.close()
    report = validate(model, val, cfg, ignore=ignore)
    (out / "report.json").write_text(json.dumps(report, indent=2))
    return report


def validate(model: YS3AMLite, samples: list[Sample], cfg: TrainConfig, conf: float = 0.5,
             ignore: TeacherLabels | None = None) -> dict:
    """Precision/recall at IoU 0.5 on the held-out samples (greedy matching by score); the teacher's
    pseudo labels count as labels here too, so the best epoch is not the one that unlearns them."""
    from ys3am_edge.eval.detect import match_counts

    model.eval()
    tp = fp = fn = 0
    for x, boxes, *_ in _batches(samples, cfg, random.Random(0), augment=False, ignore=ignore):
        for (pb, _, pc), gt in zip(predict(model, x, conf), boxes):
            a, b, c = match_counts(pb[pc == 0], gt, 0.5)  # spears only
            tp, fp, fn = tp + a, fp + b, fn + c
    p = tp / max(tp + fp, 1)
    r = tp / max(tp + fn, 1)
    f1 = 2 * p * r / max(p + r, 1e-9)
    return {"val_images": len(samples), "precision": p, "recall": r, "f1": f1, "tp": tp, "fp": fp, "fn": fn,
            "conf": conf}


def num_classes(cfg: dict) -> int:
    """Head classes of a training config: spear, and mother stalk with `stalk_class`."""
    return 2 if cfg.get("stalk_class") else 1


def _freeze(model, cfg: TrainConfig) -> list:
    """lite0: stem and the first `freeze_blocks` blocks keep their ImageNet weights. They run at
    strides 2 and 4, where backpropagation costs most on a CPU (1.2 s instead of 2.7 s a step of 16
    at 320 on 2 cores, measured); generic edges and colours is what they hold anyway."""
    if cfg.arch != "lite0" or cfg.freeze_blocks <= 0:
        return []
    bb = model.backbone
    mods = [bb._conv_stem, bb._bn0, *bb._blocks[:cfg.freeze_blocks]]
    for m in mods:
        for prm in m.parameters():
            prm.requires_grad = False
    return mods


def _param_groups(model, cfg: TrainConfig) -> list[dict]:
    if cfg.arch != "lite0":
        return [{"params": [p for p in model.parameters() if p.requires_grad], "lr": cfg.lr}]
    bb = [p for p in model.backbone.parameters() if p.requires_grad]
    return [{"params": bb, "lr": cfg.lr * cfg.backbone_lr}, {"params": model.head_parameters(), "lr": cfg.lr}]

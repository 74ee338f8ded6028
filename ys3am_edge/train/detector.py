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
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from ys3am_edge.data import Dataset, Sample, read_any, split_by_blocks
from ys3am_edge.errors import UserError
from ys3am_edge.perception.postprocess import decode, letterbox
from ys3am_edge.progress import Progress
from ys3am_edge.train.checkpoint import resume_state, save_atomic
from ys3am_edge.train.model import ExportHead, YS3AMLite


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


def _load(sample: Sample, size: int, rng: random.Random, augment: bool):
    img = cv2.imread(str(sample.image), cv2.IMREAD_COLOR)
    if img is None:
        return None
    rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    h, w = rgb.shape[:2]
    boxes = np.array([i.box for i in sample.instances], np.float32).reshape(-1, 4) * [w, h, w, h]
    if augment:
        if rng.random() < 0.5:
            rgb = rgb[:, ::-1].copy()
            boxes[:, [0, 2]] = w - boxes[:, [2, 0]]
        hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV).astype(np.float32)
        hsv[..., 0] = (hsv[..., 0] + rng.uniform(-6, 6)) % 180
        hsv[..., 1:] *= [rng.uniform(0.7, 1.3), rng.uniform(0.6, 1.4)]
        rgb = cv2.cvtColor(np.clip(hsv, 0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB)
    x, lb = letterbox(rgb, size)
    boxes = boxes * lb.scale + [lb.pad_x, lb.pad_y, lb.pad_x, lb.pad_y]
    return x[0], boxes


def build_targets(boxes: list[np.ndarray], size: int, stride: int = YS3AMLite.STRIDE):
    """Per image: cls target (H*W,) in {0,1} and the GT box (H*W,4) of each positive cell. A cell is
    positive when its centre lies inside a box and near its centre (1.5 strides, or 40 % of the
    box's extent if larger); overlapping boxes go to the smaller one."""
    g = size // stride
    c = (np.arange(g) + 0.5) * stride
    gx, gy = np.meshgrid(c, c)
    gx, gy = gx.reshape(-1), gy.reshape(-1)
    cls_t = np.zeros((len(boxes), g * g), np.float32)
    box_t = np.zeros((len(boxes), g * g, 4), np.float32)
    for i, b in enumerate(boxes):
        if len(b) == 0:
            continue
        cx, cy = (b[:, 0] + b[:, 2]) / 2, (b[:, 1] + b[:, 3]) / 2
        w, h = b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]
        inside = (gx[:, None] > b[:, 0]) & (gx[:, None] < b[:, 2]) & (gy[:, None] > b[:, 1]) & (gy[:, None] < b[:, 3])
        near = (np.abs(gx[:, None] - cx) < np.maximum(1.5 * stride, 0.4 * w)) & \
            (np.abs(gy[:, None] - cy) < np.maximum(1.5 * stride, 0.4 * h))
        # Very thin boxes may hold no cell centre: take the nearest cell to their centre instead.
        ok = inside & near
        for j in np.nonzero(~ok.any(axis=0))[0]:
            ok[np.argmin((gx - cx[j]) ** 2 + (gy - cy[j]) ** 2), j] = True
        area = np.where(ok, (w * h)[None, :], np.inf)
        best = np.argmin(area, axis=1)
        pos = np.isfinite(area[np.arange(len(gx)), best])
        cls_t[i, pos] = 1.0
        box_t[i, pos] = b[best[pos]]
    return torch.from_numpy(cls_t), torch.from_numpy(box_t)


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


def detector_loss(logits, ltrb, cls_t, box_t, stride: int = YS3AMLite.STRIDE):
    n, _, h, w = logits.shape
    lg = logits.reshape(n, -1)
    p = torch.sigmoid(lg)
    ce = F.binary_cross_entropy_with_logits(lg, cls_t, reduction="none")
    pt = p * cls_t + (1 - p) * (1 - cls_t)
    focal = ce * (1 - pt) ** 2 * (0.25 * cls_t + 0.75 * (1 - cls_t))
    npos = cls_t.sum().clamp(min=1.0)
    loss_cls = focal.sum() / npos
    pos = cls_t > 0
    if pos.any():
        c = (torch.arange(h, dtype=logits.dtype) + 0.5) * stride
        gy, gx = torch.meshgrid(c, (torch.arange(w, dtype=logits.dtype) + 0.5) * stride, indexing="ij")
        gx, gy = gx.reshape(-1).expand(n, -1)[pos], gy.reshape(-1).expand(n, -1)[pos]
        d = ltrb.reshape(n, 4, -1).permute(0, 2, 1)[pos]
        pred = torch.stack([gx - d[:, 0], gy - d[:, 1], gx + d[:, 2], gy + d[:, 3]], dim=1)
        loss_box = (1 - _giou(pred, box_t[pos])).mean()
    else:
        loss_box = logits.sum() * 0
    return loss_cls + 2.0 * loss_box, float(loss_cls.detach()), float(loss_box.detach())


def _batches(samples, cfg: TrainConfig, rng: random.Random, augment: bool):
    order = list(range(len(samples)))
    if augment:
        rng.shuffle(order)
    for i in range(0, len(order), cfg.batch):
        xs, bs = [], []
        for j in order[i:i + cfg.batch]:
            got = _load(samples[j], cfg.size, rng, augment)
            if got is not None:
                xs.append(got[0])
                bs.append(got[1])
        if xs:
            yield torch.from_numpy(np.stack(xs)), bs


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
    model = YS3AMLite(cfg.width, act=cfg.act)
    if cfg.init:
        try:
            model.load_state_dict(torch.load(cfg.init, map_location="cpu", weights_only=False)["model"])
        except (OSError, KeyError, RuntimeError) as err:
            raise UserError(f"--init {cfg.init}: not a detector checkpoint of this width ({err})") from None
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=1e-4)
    steps_per_epoch = math.ceil(len(train) / cfg.batch)
    total = cfg.epochs * steps_per_epoch
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=max(total, 1), pct_start=0.1)
    start_epoch, step, best = 0, 0, float("inf")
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
    for epoch in range(start_epoch, cfg.epochs):
        model.train()
        t0, losses = time.time(), []
        for x, boxes in _batches(train, cfg, rng, augment=True):
            cls_t, box_t = build_targets(boxes, cfg.size)
            logits, ltrb = model(x)
            loss, lc, lb = detector_loss(logits, ltrb, cls_t, box_t)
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
        rec = {"epoch": epoch, "step": step, "loss": float(mean[0]), "loss_cls": float(mean[1]),
               "loss_box": float(mean[2]), "seconds": round(time.time() - t0, 1)}
        log.write(json.dumps(rec) + "\n")
        log.flush()
        state = {"model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(), "epoch": epoch,
                 "step": step, "best": min(best, rec["loss"]), "rng": rng.getstate(), "config": asdict(cfg)}
        save_atomic(state, last)
        if rec["loss"] < best:
            best = rec["loss"]
            torch.save({"model": model.state_dict(), "config": asdict(cfg)}, out / "best.pt")
        if cfg.max_steps and step >= cfg.max_steps:
            break
    log.close()
    report = validate(model, val, cfg)
    (out / "report.json").write_text(json.dumps(report, indent=2))
    return report


def validate(model: YS3AMLite, samples: list[Sample], cfg: TrainConfig, conf: float = 0.5) -> dict:
    """Precision/recall at IoU 0.5 on the held-out samples (greedy matching by score)."""
    from ys3am_edge.eval.detect import match_counts

    model.eval()
    tp = fp = fn = 0
    for x, boxes in _batches(samples, cfg, random.Random(0), augment=False):
        for (pb, _, _), gt in zip(predict(model, x, conf), boxes):
            a, b, c = match_counts(pb, gt, 0.5)
            tp, fp, fn = tp + a, fp + b, fn + c
    p = tp / max(tp + fp, 1)
    r = tp / max(tp + fn, 1)
    return {"val_images": len(samples), "precision": p, "recall": r, "tp": tp, "fp": fp, "fn": fn, "conf": conf}

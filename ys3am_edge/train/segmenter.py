"""Box-prompted segmenter (extra `train`): a small U-Net from scratch, or a decoder on a pretrained
EfficientNet-Lite0 encoder (`arch`), on square crops with the box as a fourth input channel and the
frame's other boxes as an optional fifth; trained on instance polygons with jittered boxes (as a
detector would give them).
Same checkpoint/resume/log conventions as the detector trainer."""

from __future__ import annotations

import json
import random
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ys3am_edge.data import read_any, split_by_blocks
from ys3am_edge.errors import UserError
from ys3am_edge.perception.segmenter import CROP, MARGIN, crop_boxes
from ys3am_edge.progress import Progress
from ys3am_edge.train.checkpoint import resume_state, save_atomic


def _cbh(cin, cout):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout), nn.Hardswish(),
                         nn.Conv2d(cout, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout), nn.Hardswish())


class BoxSegmenter(nn.Module):
    def __init__(self, c: int = 16, cin: int = 4):
        super().__init__()
        self.cin = cin
        self.e1, self.e2, self.e3 = _cbh(cin, c), _cbh(c, 2 * c), _cbh(2 * c, 4 * c)
        self.d2, self.d1 = _cbh(6 * c, 2 * c), _cbh(3 * c, c)
        self.out = nn.Conv2d(c, 1, 1)

    def forward(self, x):
        a = self.e1(x)
        b = self.e2(F.max_pool2d(a, 2))
        c = self.e3(F.max_pool2d(b, 2))
        d = self.d2(torch.cat([F.interpolate(c, scale_factor=2.0, mode="nearest"), b], 1))
        e = self.d1(torch.cat([F.interpolate(d, scale_factor=2.0, mode="nearest"), a], 1))
        return self.out(e)


def _cbr(cin, cout, k=3):
    return nn.Sequential(nn.Conv2d(cin, cout, k, 1, k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU())


class BoxSegmenterLite0(nn.Module):
    """The same box-prompted contract on a pretrained encoder: EfficientNet-Lite0's stem and first
    five blocks (ImageNet weights) encode the RGB crop at strides 2, 4 and 8, where a 4 000-crop
    training set cannot teach a from-scratch U-Net what a spear's edge is against leaves and a
    touching neighbour. The prompt channels (the box, the other boxes) are pooled into every decoder
    level, so which spear to segment is decided at each scale; a full-resolution branch over all
    input channels keeps thin spears' edges. ReLU throughout: it folds into int8 convolutions."""

    BLOCKS = (0, 2, 4)  # last block at stride 2 (16 ch), 4 (24 ch), 8 (40 ch)

    def __init__(self, cin: int = 5, c: int = 16, pretrained: bool = True):
        super().__init__()
        from ys3am_edge.train.backbone import EfficientNetLite0

        self.cin = cin
        enc = EfficientNetLite0(depth=2)
        if pretrained:
            enc.load_pretrained()
        enc._blocks = enc._blocks[: self.BLOCKS[-1] + 1]
        self.enc = enc
        k = cin - 3  # prompt channels
        self.full = _cbr(cin, c)
        self.d8 = _cbr(40 + k, 40)
        self.d4 = _cbr(40 + 24 + k, 32)
        self.d2 = _cbr(32 + 16 + k, 24)
        self.d1 = _cbr(24 + c, c)
        self.out = nn.Conv2d(c, 1, 1)

    def forward(self, x):
        p = x[:, 3:]
        y = self.enc.stem(x[:, :3])
        feats = []
        for i, block in enumerate(self.enc._blocks):
            y = block(y)
            if i in self.BLOCKS:
                feats.append(y)
        f2, f4, f8 = feats
        up = lambda t: F.interpolate(t, scale_factor=2.0, mode="nearest")  # noqa: E731
        d = self.d8(torch.cat([f8, F.avg_pool2d(p, 8)], 1))
        d = self.d4(torch.cat([up(d), f4, F.avg_pool2d(p, 4)], 1))
        d = self.d2(torch.cat([up(d), f2, F.avg_pool2d(p, 2)], 1))
        d = self.d1(torch.cat([up(d), self.full(x)], 1))
        return self.out(d)


def build_segmenter(arch: str, channels: int, cin: int, pretrained: bool = True) -> nn.Module:
    if arch == "unet":
        return BoxSegmenter(channels, cin)
    if arch == "lite0":
        return BoxSegmenterLite0(cin, channels, pretrained=pretrained)
    raise UserError(f"segmenter arch {arch!r}: 'unet' or 'lite0'")


class Probabilities(nn.Module):
    def __init__(self, m):
        super().__init__()
        self.m = m

    def forward(self, x):
        return torch.sigmoid(self.m(x))


@dataclass
class SegConfig:
    epochs: int = 5
    batch: int = 64
    lr: float = 3e-3
    seed: int = 0
    threads: int = 2
    max_steps: int = 0
    jitter: float = 0.1
    crop: int = 48  # input side in pixels (a multiple of 4); 48 measured as good as 64, twice as fast
    channels: int = 10  # width of the first level (the U-Net doubles it twice)
    context: bool = False  # a fifth input channel with the frame's other boxes (touching spears)
    init: str = ""  # start from this checkpoint's weights (e.g. fine-tune a sim+real model on real crops)
    arch: str = "unet"  # "unet" (from scratch) or "lite0" (ImageNet-pretrained encoder; crop a multiple of 8)
    color_jitter: float = 0.0  # per-channel gain and brightness shift of the RGB crop, +- this fraction
    margin: float = MARGIN  # the box grown by this fraction of its side on each edge before cropping
    # the box's bottom edge raised by up to this fraction of its height (uniform, after the jitter): the
    # detector's boxes often stop above the base (docs/perception-field.md §34), and the mask should
    # follow the spear down to the crop's edge instead of ending with the box
    base_cut: float = 0.0
    # each other box left out of the fifth channel with this probability: at run time the channel holds
    # the detector's boxes, and it misses neighbours (a third to a half of the harvester's spears), while
    # a labelled sim frame lists every one; a mask that leans on the channel to stop at a neighbour then
    # runs into it (docs/harvest.md, eighteenth session: the wrong-spear and immature cuts are such masks)
    context_drop: float = 0.0
    # the detector's own boxes over the training images (`train prompts` JSON): crops around them too,
    # the target the matched label's polygon or nothing for a box on no spear (train/prompts.py)
    prompts: str = ""
    prompt_jitter: float = 0.03  # each detector box's edges moved by up to this fraction of its side


def _crop_target(mask: np.ndarray | None, win, crop: int) -> np.ndarray:
    """The target over a crop window, resized to the crop: (1, crop, crop) float32 0/1; all zero for
    a box on no spear (`mask` None)."""
    if mask is None:
        return np.zeros((1, crop, crop), np.float32)
    wx0, wy0, wx1, wy1 = win
    m = cv2.resize(mask[wy0:wy1, wx0:wx1].astype(np.float32), (crop, crop), interpolation=cv2.INTER_LINEAR)
    return (m > 0.5).astype(np.float32)[None]


def _drop(boxes: np.ndarray, p: float, rng: random.Random) -> np.ndarray:
    return boxes[[rng.random() >= p for _ in range(len(boxes))]] if p > 0 and len(boxes) else boxes


def _prompt_instances(img, s, recs, rng: random.Random, jitter: float, crop: int, context: bool, margin: float,
                      context_drop: float):
    """Crops around the detector's boxes of the image (`train prompts` records): the target is the
    matched label's whole polygon, or nothing for a box on no spear; the fifth channel holds the
    detector's other boxes, as at run time (not the stalk sections cut from the truth)."""
    from ys3am_edge.train.prompts import trainable

    h, w = img.shape[:2]
    boxes = np.array([r["box"] for r in recs], float).reshape(-1, 4) * [w, h, w, h]
    seen = np.array([r.get("source", "detector") == "detector" for r in recs], bool)  # the run-time context
    for k, r in enumerate(recs):
        if not trainable(r) or r["match"] >= len(s.instances):
            continue
        mask = None
        if r["match"] >= 0:
            mask = np.zeros((h, w), np.uint8)
            cv2.fillPoly(mask, [np.round(s.instances[r["match"]].polygon * [w, h]).astype(np.int32)], 1)
        b = boxes[k]
        bw, bh = max(b[2] - b[0], 1.0), max(b[3] - b[1], 1.0)
        box = (b + np.array([rng.uniform(-jitter, jitter) for _ in range(4)]) * [bw, bh, bw, bh])[None]
        others = _drop(boxes[seen & (np.arange(len(recs)) != k)], context_drop, rng)
        x, win = crop_boxes(img, box, crop, margin=margin, context=context, others=others)
        wx0, wy0, wx1, wy1 = win[0]
        if wx1 - wx0 < 2 or wy1 - wy0 < 2:
            continue
        yield x[0], _crop_target(mask, win[0], crop)


def _instances(samples, rng: random.Random, jitter: float, cache: dict, crop: int = CROP, context: bool = False,
               margin: float = MARGIN, base_cut: float = 0.0, context_drop: float = 0.0,
               prompts: dict | None = None, prompt_jitter: float = 0.0, label_crops: bool = True):
    """(crop input, crop mask) pairs for every instance of the samples, boxes jittered (the bottom edge
    raised by up to `base_cut` of the height besides); with `context` the other labelled boxes of
    the image, jittered too, fill the fifth channel, each left out with probability `context_drop`.
    The target is the whole polygon in the crop. With `prompts` (`train prompts` records by image
    key), each image's detector boxes follow its labels' (`_prompt_instances`); without `label_crops`,
    only those."""
    from ys3am_edge.train.prompts import image_key

    for s in samples:
        recs = prompts.get(image_key(s.image)) if prompts else None
        if not s.instances and not recs:
            continue
        img = cache.get(s.image)
        if img is None:
            bgr = cv2.imread(str(s.image), cv2.IMREAD_COLOR)
            if bgr is None:
                continue
            img = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        h, w = img.shape[:2]
        allboxes = np.array([i.box for i in s.instances], float).reshape(-1, 4) * [w, h, w, h]
        for k, inst in enumerate(s.instances if label_crops else ()):
            poly = np.round(inst.polygon * [w, h]).astype(np.int32)
            mask = np.zeros((h, w), np.uint8)
            cv2.fillPoly(mask, [poly], 1)
            x0, y0, x1, y1 = np.array(inst.box) * [w, h, w, h]
            bw, bh = x1 - x0, y1 - y0
            j = [rng.uniform(-jitter, jitter) for _ in range(4)]
            if base_cut > 0:
                j[3] -= rng.uniform(0.0, base_cut)
            box = np.array([[x0 + j[0] * bw, y0 + j[1] * bh, x1 + j[2] * bw, y1 + j[3] * bh]])
            others = _drop(np.delete(allboxes, k, axis=0), context_drop, rng)
            if len(others):
                ow = np.maximum(others[:, 2:] - others[:, :2], 1.0)
                others = others + np.array([rng.uniform(-jitter, jitter) for _ in range(4)]) * np.tile(ow, 2)
            x, win = crop_boxes(img, box, crop, margin=margin, context=context, others=others)
            wx0, wy0, wx1, wy1 = win[0]
            if wx1 - wx0 < 2 or wy1 - wy0 < 2:
                continue
            yield x[0], _crop_target(mask, win[0], crop)
        if recs:
            yield from _prompt_instances(img, s, recs, rng, prompt_jitter, crop, context, margin, context_drop)


def _loss(logits, target):
    bce = F.binary_cross_entropy_with_logits(logits, target)
    p = torch.sigmoid(logits)
    inter = (p * target).sum((1, 2, 3))
    dice = 1 - (2 * inter + 1) / (p.sum((1, 2, 3)) + target.sum((1, 2, 3)) + 1)
    return bce + dice.mean()


def _batches(samples, cfg: SegConfig, rng, augment: bool, prompts: dict | None = None, label_crops: bool = True):
    order = list(samples)
    if augment:
        rng.shuffle(order)
    xs, ys = [], []
    for x, y in _instances(order, rng, cfg.jitter if augment else 0.05, {}, cfg.crop, cfg.context, cfg.margin,
                           cfg.base_cut if augment else 0.0, cfg.context_drop if augment else 0.0,
                           prompts, cfg.prompt_jitter if augment else 0.0, label_crops):
        if augment and rng.random() < 0.5:
            x, y = x[:, :, ::-1].copy(), y[:, :, ::-1].copy()
        if augment and cfg.color_jitter:
            j = cfg.color_jitter
            gain = np.array([rng.uniform(1 - j, 1 + j) for _ in range(3)], np.float32)[:, None, None]
            x = x.copy()
            x[:3] = np.clip(x[:3] * gain + np.float32(rng.uniform(-j, j)), 0.0, 1.0)
        xs.append(x)
        ys.append(y)
        if len(xs) == cfg.batch:
            yield torch.from_numpy(np.stack(xs)), torch.from_numpy(np.stack(ys))
            xs, ys = [], []
    if xs:
        yield torch.from_numpy(np.stack(xs)), torch.from_numpy(np.stack(ys))


def train_segmenter(data: str, out: Path, cfg: SegConfig, resume: bool = True) -> dict:
    if cfg.crop % 4:  # the U-Net halves it twice
        raise UserError(f"train segmenter: --crop {cfg.crop} must be a multiple of 4")
    if cfg.arch == "lite0" and cfg.crop % 8:  # the encoder halves it three times
        raise UserError(f"train segmenter: --arch lite0 needs --crop a multiple of 8 (got {cfg.crop})")
    if cfg.context_drop > 0 and not cfg.context:  # it thins the fifth channel, which only --context adds
        raise UserError(f"train segmenter: --context-drop {cfg.context_drop:g} needs --context")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    rng = random.Random(cfg.seed)
    ds = read_any(data)
    if not ds.n_instances:
        raise UserError(f"--data {data}: no labelled instances")
    train, val = split_by_blocks(ds.samples, 0.1, seed=cfg.seed)
    model = build_segmenter(cfg.arch, cfg.channels, 5 if cfg.context else 4, pretrained=not cfg.init)
    if cfg.init:
        try:
            model.load_state_dict(torch.load(cfg.init, map_location="cpu", weights_only=False)["model"])
        except (OSError, KeyError, RuntimeError) as err:
            raise UserError(f"--init {cfg.init}: not a segmenter checkpoint of these channels ({err})") from None
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=1e-4)
    start, step = 0, 0
    last = out / "last.pt"
    ck = resume_state(last, asdict(cfg)) if resume else None
    if ck is not None:
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        start, step = ck["epoch"] + 1, ck["step"]
        rng.setstate(ck["rng"])
    prompts = None
    if cfg.prompts:
        from ys3am_edge.train.prompts import image_key, read_prompts, trainable

        prompts = read_prompts(cfg.prompts)
        if not any(image_key(s.image) in prompts for s in ds.samples):
            raise UserError(f"--prompts {cfg.prompts}: none of its images is in --data (made for other data?)")
    n_inst = sum(len(s.instances) for s in train)
    if prompts:
        n_inst += sum(trainable(r) for s in train for r in prompts.get(image_key(s.image), ()))
    # batches per epoch: every full one and the last partial one (a crop too small to cut is skipped, so
    # at most this many)
    per_epoch = max(-(-n_inst // cfg.batch), 1)
    total = max(cfg.epochs - start, 1) * per_epoch
    if cfg.max_steps:
        total = max(min(total, cfg.max_steps - step), 1)
    progress = Progress(total, "training segmenter", "steps")
    with open(out / "train.log", "a") as log:
        for epoch in range(start, cfg.epochs):
            model.train()
            t0, losses = time.time(), []
            for g in opt.param_groups:
                g["lr"] = cfg.lr * 0.5 * (1 + np.cos(np.pi * epoch / cfg.epochs))
            for x, y in _batches(train, cfg, rng, True, prompts):
                loss = _loss(model(x), y)
                opt.zero_grad()
                loss.backward()
                opt.step()
                step += 1
                losses.append(float(loss.detach()))
                progress.update()
                if cfg.max_steps and step >= cfg.max_steps:
                    break
            log.write(json.dumps({"epoch": epoch, "step": step, "loss": float(np.mean(losses)) if losses else None,
                                  "seconds": round(time.time() - t0, 1)}) + "\n")
            log.flush()
            save_atomic({"model": model.state_dict(), "opt": opt.state_dict(), "epoch": epoch, "step": step,
                         "rng": rng.getstate(), "config": asdict(cfg)}, last)
            if cfg.max_steps and step >= cfg.max_steps:
                break
    torch.save({"model": model.state_dict(), "config": asdict(cfg)}, out / "best.pt")
    report = validate(model, val, cfg, prompts)
    (out / "report.json").write_text(json.dumps(report, indent=2))
    return report


@torch.no_grad()
def validate(model, samples, cfg: SegConfig, prompts: dict | None = None) -> dict:
    """Mask IoU on crops around the validation images' label boxes; with `prompts`, also on the
    detector's boxes that match a label (`prompt_miou`) and the share of its boxes on no spear whose
    mask comes out empty (under 2 % of the crop: `no_spear_emptied`)."""
    model.eval()

    def run(prompted: dict | None):
        ious, emptied = [], []
        for x, y in _batches(samples, cfg, random.Random(0), False, prompted, label_crops=prompted is None):
            p = (torch.sigmoid(model(x)) > 0.5).float()
            inter = (p * y).sum((1, 2, 3))
            union = ((p + y) > 0).float().sum((1, 2, 3)).clamp(min=1)
            # a label crop counts whatever its target; of the detector's boxes, those on no spear are
            # scored by whether their mask came out empty
            empty = y.sum((1, 2, 3)) == 0 if prompted is not None else torch.zeros(len(y), dtype=torch.bool)
            ious += (inter / union)[~empty].tolist()
            emptied += (p.mean((1, 2, 3))[empty] < 0.02).tolist()
        return ious, emptied

    ious, _ = run(None)
    report = {"val_instances": len(ious), "crop_miou": float(np.mean(ious)) if ious else float("nan")}
    if prompts:
        prompted, emptied = run(prompts)
        report.update({"val_prompt_crops": len(prompted) + len(emptied),
                       "prompt_miou": float(np.mean(prompted)) if prompted else float("nan"),
                       "val_no_spear_boxes": len(emptied),
                       "no_spear_emptied": float(np.mean(emptied)) if emptied else float("nan")})
    return report


def export_segmenter(checkpoint: Path, out: Path, int8_friendly: bool = False) -> Path:
    """ONNX with a dynamic batch; `int8_friendly` writes HardSwish as Add/Clip/Mul (the graph the
    int8 copy is quantized from, see `model.HardSwishQ`)."""
    ck = torch.load(checkpoint, weights_only=False)
    cfg = ck.get("config", {})
    crop = cfg.get("crop", 64)  # checkpoints from before crop was configurable used 64
    cin = 5 if cfg.get("context") else 4
    m = build_segmenter(cfg.get("arch", "unet"), cfg.get("channels", 16), cin, pretrained=False)
    m.load_state_dict(ck["model"])
    m.eval()
    if isinstance(m, BoxSegmenterLite0):
        m.enc.fold_input_normalization()  # the graph starts with a convolution, not a float Sub/Div
    if int8_friendly:
        from ys3am_edge.train.model import int8_friendly_activations

        int8_friendly_activations(m)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(Probabilities(m), (torch.zeros(1, cin, crop, crop),), str(out), input_names=["crops"],
                      output_names=["masks"], opset_version=17,
                      dynamic_axes={"crops": {0: "boxes"}, "masks": {0: "boxes"}}, dynamo=False)
    return out

"""A training checkpoint rebuilt from an exported detector (ONNX fp32, or int8 QDQ dequantized), so
training can start from a shipped model whose checkpoint is gone.

The export folded every BatchNorm into its convolution, every re-parameterizable block into one
kernel and the input normalization into the stem. Going back, each folded convolution becomes the
training form's convolution with the folded kernel, and its BatchNorm is set so that in eval mode it
adds the folded bias and nothing else: running mean and std are the convolution's own output
statistics, measured on calibration images, with gamma = std and beta = mean + bias. Then the
batch statistics of a training step are about the running ones, and the first steps start where the
exported model is instead of re-learning every normalization. A RepConv's extra branches (1x1 and
identity) start at zero (gamma = beta = 0), so they contribute nothing until trained.

With an int8 source the weights are on the int8 grid (dequantized: `qdq.conv_weights`): a starting
point for fine-tuning, within a mAP50 point of the int8 model (docs/perception-field.md §24).
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ys3am_edge.errors import UserError
from ys3am_edge.train.backbone import MEAN, STD
from ys3am_edge.train.model import RepConv, build_detector

BN_AFTER = {"_expand_conv": "_bn0", "_depthwise_conv": "_bn1", "_project_conv": "_bn2"}


def module_path(node_name: str) -> str:
    """'/model/fuse/fuse.0/dw/fused/Conv' -> 'fuse.0.dw.fused' (the exporter writes a container's
    child as 'parent.index' after the parent's own scope)."""
    parts = node_name.strip("/").split("/")[:-1]
    if parts and parts[0] == "model":
        parts = parts[1:]
    out: list[str] = []
    for p in parts:
        if out and p.startswith(out[-1] + "."):
            out[-1] = p
        else:
            out.append(p)
    return ".".join(out)


def _float_convs(onnx_path: Path) -> list[tuple[str, np.ndarray, np.ndarray | None]]:
    """(module path, weight, bias) of every convolution, int8 weights dequantized."""
    import onnx

    from ys3am_edge.train.qdq import conv_weights

    out = []
    for n, w, b in conv_weights(onnx.load(str(onnx_path))):
        if w is None:
            raise UserError(f"{onnx_path}: convolution {n.name} has no constant weight")
        out.append((module_path(n.name), w, b))
    return out


def _targets(model: nn.Module, path: str, encoder: str = "backbone"
             ) -> tuple[nn.Conv2d, nn.BatchNorm2d | None, RepConv | None]:
    """The training form's convolution for an exported one, its BatchNorm, and its RepConv if any.
    `encoder`: the EfficientNet-Lite0 module's path (its stem was folded as `folded_stem`)."""
    if path.endswith(".fused"):
        rep = model.get_submodule(path[: -len(".fused")])
        return rep.main[0], rep.main[1], rep
    if path == f"{encoder}.folded_stem":
        enc = model.get_submodule(encoder)
        return enc._conv_stem, enc._bn0, None
    conv = model.get_submodule(path)
    head, _, last = path.rpartition(".")
    if last in BN_AFTER:
        return conv, model.get_submodule(f"{head}.{BN_AFTER[last]}"), None
    if last == "0" and isinstance(model.get_submodule(f"{head}.1"), nn.BatchNorm2d):
        return conv, model.get_submodule(f"{head}.1"), None
    return conv, None, None


def _load_folded(model: nn.Module, convs, onnx_path: Path, what: str, encoder: str = "backbone") -> list:
    """Copy the exported convolutions into `model`'s training form, each BatchNorm set to "add the
    bias" (so the model computes the export); returns (BatchNorm, conv, bias) for `_calibrate`."""
    bns: list[tuple[nn.BatchNorm2d, nn.Conv2d, torch.Tensor]] = []
    for path, w, b in convs:
        try:
            conv, bn, rep = _targets(model, path, encoder)
        except AttributeError:
            raise UserError(f"{onnx_path}: convolution {path!r} is not in a {what}") from None
        w = torch.from_numpy(np.array(w, np.float32))
        b = torch.zeros(w.shape[0]) if b is None else torch.from_numpy(np.array(b, np.float32))
        if path == f"{encoder}.folded_stem":  # undo the folded (x - MEAN) / STD: w' = w / STD, b' = b - sum(w' MEAN)
            std, mean = torch.tensor(STD).reshape(1, 3, 1, 1), torch.tensor(MEAN).reshape(1, 3, 1, 1)
            b = b + (w * mean).sum(dim=(1, 2, 3))
            w = w * std
        if tuple(conv.weight.shape) != tuple(w.shape):
            raise UserError(f"{onnx_path}: {path} has weights {tuple(w.shape)}, the {what} {tuple(conv.weight.shape)}")
        conv.weight.copy_(w)
        if bn is None:
            if conv.bias is None:
                raise UserError(f"{onnx_path}: {path} has a bias but no BatchNorm to carry it")
            conv.bias.copy_(b)
            continue
        if rep is not None:  # the extra branches start silent
            for extra in (rep.scale[1] if rep.scale is not None else None, rep.identity):
                if extra is not None:
                    extra.weight.zero_()
                    extra.bias.zero_()
        # first pass: BN as "add the bias" (mean 0, var 1 - eps, gamma 1), so the model is the export
        bn.running_mean.zero_()
        bn.running_var.fill_(1.0 - bn.eps)
        bn.weight.fill_(1.0)
        bn.bias.copy_(b)
        bns.append((bn, conv, b))
    return bns


def _calibrate(model: nn.Module, bns: list, calib: list[np.ndarray]) -> None:
    """Each BatchNorm's running statistics set to its convolution's output statistics on `calib`
    (model inputs), gamma = std and beta = mean + bias: eval mode still computes the export, and a
    training step's batch statistics start near the running ones."""
    stats: dict[int, list[torch.Tensor]] = {}
    hooks = [conv.register_forward_hook(lambda mod, inp, out, k=k: stats.setdefault(k, []).append(
        torch.stack([out.mean(dim=(0, 2, 3)), (out * out).mean(dim=(0, 2, 3))])))
        for k, (_, conv, _) in enumerate(bns)]
    try:
        for x in calib:
            model(torch.from_numpy(np.ascontiguousarray(x, np.float32)))
    finally:
        for h in hooks:
            h.remove()
    for k, (bn, _, b) in enumerate(bns):
        if k not in stats:
            continue
        mean, m2 = torch.stack(stats[k]).mean(dim=0)
        std = torch.sqrt(torch.clamp(m2 - mean * mean, min=1e-6))
        bn.running_mean.copy_(mean)
        bn.running_var.copy_(std * std - bn.eps)
        bn.weight.copy_(std)
        bn.bias.copy_(mean + b)


@torch.no_grad()
def detector_from_onnx(onnx_path: Path, config: dict, calib: list[np.ndarray]) -> nn.Module:
    """The training-form detector of `config` (the card's training config) carrying the weights of
    `onnx_path`; `calib`: NCHW float32 [0, 1] images for the BatchNorm statistics."""
    from ys3am_edge.train.detector import num_classes

    model = build_detector(config.get("arch", "lite0"), config.get("width", 1.0), act=config.get("act", "hardswish"),
                           pretrained=False, depth=config.get("depth", 3), num_classes=num_classes(config)).eval()
    bns = _load_folded(model, _float_convs(onnx_path), onnx_path,
                       f"{config.get('arch', 'lite0')} detector of this configuration")
    _calibrate(model, bns, calib)
    return model


def _segmenter_path(path: str) -> str:
    """An exported segmenter's convolution path (under the `Probabilities` wrapper `m`, the encoder's
    scope dropped by the exporter) -> the module path in `BoxSegmenterLite0`."""
    path = path.removeprefix("m.")
    return f"enc.{path}" if path == "folded_stem" or path.startswith("_blocks.") else path


@torch.no_grad()
def segmenter_from_onnx(onnx_path: Path, config: dict, calib: list[np.ndarray]) -> nn.Module:
    """The training-form lite0 segmenter of `config` (the card's training_config) carrying the weights
    of `onnx_path`; `calib`: (B, C, crop, crop) float32 crops for the BatchNorm statistics."""
    from ys3am_edge.train.segmenter import build_segmenter

    if config.get("arch", "unet") != "lite0":
        raise UserError(f"{onnx_path}: only a lite0 segmenter can be rebuilt (its card says {config.get('arch')!r})")
    model = build_segmenter("lite0", config.get("channels", 16), 5 if config.get("context") else 4,
                            pretrained=False).eval()
    convs = [(_segmenter_path(p), w, b) for p, w, b in _float_convs(onnx_path)]
    bns = _load_folded(model, convs, onnx_path, "lite0 segmenter of this configuration", encoder="enc")
    _calibrate(model, bns, calib)
    return model


def checkpoint_from_model(onnx_path: Path, out: Path, calib_images: list[Path], config: dict | None = None) -> dict:
    """Write `out` (the trainers' checkpoint format: {"model", "config"}) for the detector `onnx_path`,
    its training config from the model card unless given. Returns the config."""
    import cv2

    from ys3am_edge.perception.postprocess import letterbox
    from ys3am_edge.perception.session import load_card
    from ys3am_edge.train.checkpoint import save_atomic
    from ys3am_edge.train.detector import TrainConfig

    card = load_card(onnx_path, require=True) or {}
    cfg = dict(config or (card.get("training") or {}).get("config") or {})
    if not cfg:
        raise UserError(f"{onnx_path}: its card has no training.config; give the architecture")
    known = asdict(TrainConfig())
    cfg = {k: v for k, v in {**known, **cfg}.items() if k in known}
    size = int(card.get("input_size", cfg.get("size", 320)))
    calib = []
    for p in calib_images:
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is not None:
            calib.append(letterbox(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), size)[0])
    if not calib:
        raise UserError("checkpoint: no readable calibration image")
    model = detector_from_onnx(onnx_path, cfg, calib)
    cfg["init"] = f"{Path(onnx_path).name} (sha256 {card.get('sha256', '?')[:12]}), rebuilt by train from-model"
    out.parent.mkdir(parents=True, exist_ok=True)
    save_atomic({"model": model.state_dict(), "config": cfg}, out)
    return cfg


def model_channels(onnx_path: Path) -> int:
    """The exported model's input channels: 3 for a detector, 4 or 5 for a box-prompted segmenter."""
    import onnx

    dims = onnx.load(str(onnx_path), load_external_data=False).graph.input[0].type.tensor_type.shape.dim
    return int(dims[1].dim_value) if len(dims) == 4 and dims[1].dim_value else 3


def segmenter_checkpoint_from_model(onnx_path: Path, out: Path, calib_data: str, n_crops: int = 256) -> dict:
    """Write `out` ({"model", "config"}, as `train segmenter` writes best.pt) for the segmenter
    `onnx_path`, its training config from the card; the BatchNorm statistics from up to `n_crops`
    crops around the labelled spears of `calib_data`. Returns the config."""
    import random
    from dataclasses import asdict

    from ys3am_edge.data import read_any
    from ys3am_edge.perception.session import load_card
    from ys3am_edge.train.checkpoint import save_atomic
    from ys3am_edge.train.segmenter import SegConfig, _instances

    card = load_card(onnx_path, require=True) or {}
    if not card.get("training_config"):
        raise UserError(f"{onnx_path}: its card has no training_config; the architecture is unknown")
    known = asdict(SegConfig())
    cfg = {k: v for k, v in {**known, **card["training_config"]}.items() if k in known}
    cfg["margin"] = float(card.get("crop_margin", cfg["margin"]))
    crops = [x[None] for (x, _), _ in zip(_instances(read_any(calib_data).samples, random.Random(0), 0.05, {},
                                                     cfg["crop"], cfg["context"], cfg["margin"]), range(n_crops))]
    if not crops:
        raise UserError(f"--calib {calib_data}: no labelled spear to cut calibration crops around")
    batches = [np.concatenate(crops[i:i + 32]) for i in range(0, len(crops), 32)]
    model = segmenter_from_onnx(onnx_path, cfg, batches)
    cfg["init"] = f"{Path(onnx_path).name} (sha256 {card.get('sha256', '?')[:12]}), rebuilt by train from-model"
    out.parent.mkdir(parents=True, exist_ok=True)
    save_atomic({"model": model.state_dict(), "config": cfg}, out)
    return cfg

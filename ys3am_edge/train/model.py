"""YS3AM-lite detector (PyTorch, extra `train`), after the paper's §2.3.

- Backbone of MobileOne-style re-parameterizable units: a depthwise 3x3 block and a pointwise 1x1
  block, each with parallel train-time branches (k x k conv+BN, 1x1 conv+BN, identity BN) that
  `reparameterize()` folds into one convolution with bias before export.
- HardSwish activations (the paper's CBH-S: conv, BN, HardSwish).
- Coordinate attention after every down-sampling unit (the paper's CAConv).
- Cross-scale fusion: the stride-32 and stride-16 maps are upsampled and added into stride 8
  (top-down, FPN-like), so thin spears keep fine localisation with deep context.
- Head (our choice): anchor-free at stride 8, one class logit and (l, t, r, b) distances per
  cell, FCOS-style. `ExportHead` turns it into the YOLOv8 layout [1, 4 + C, N] (cx, cy, w, h in
  input pixels, sigmoid scores), so the runtime decodes our models and external ones alike.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

ACTIVATIONS = ("hardswish", "relu6")


def make_act(name: str) -> nn.Module:
    """HardSwish (the paper's CBH-S) or ReLU6, the int8-friendly alternative: ONNX Runtime fuses
    Relu/Clip into a quantized convolution, whereas HardSwish becomes a float HardSigmoid between
    DequantizeLinear and QuantizeLinear and a Mul (see docs/detection-notes.md for the cost)."""
    if name == "hardswish":
        return nn.Hardswish()
    if name == "relu6":
        return nn.ReLU6()
    raise ValueError(f"activation {name!r}: expected one of {', '.join(ACTIVATIONS)}")


class RepConv(nn.Module):
    """k x k conv + BN, plus 1x1 conv + BN and identity BN branches at train time; one conv after
    `reparameterize()`."""

    def __init__(self, cin: int, cout: int, k: int = 3, stride: int = 1, groups: int = 1):
        super().__init__()
        self.cin, self.cout, self.k, self.stride, self.groups = cin, cout, k, stride, groups
        self.main = nn.Sequential(nn.Conv2d(cin, cout, k, stride, k // 2, groups=groups, bias=False),
                                  nn.BatchNorm2d(cout))
        self.scale = (nn.Sequential(nn.Conv2d(cin, cout, 1, stride, 0, groups=groups, bias=False),
                                    nn.BatchNorm2d(cout)) if k > 1 else None)
        self.identity = nn.BatchNorm2d(cout) if cin == cout and stride == 1 else None
        self.fused: nn.Conv2d | None = None

    def forward(self, x):
        if self.fused is not None:
            return self.fused(x)
        y = self.main(x)
        if self.scale is not None:
            y = y + self.scale(x)
        if self.identity is not None:
            y = y + self.identity(x)
        return y

    @staticmethod
    def _fold(kernel: torch.Tensor, bn: nn.BatchNorm2d) -> tuple[torch.Tensor, torch.Tensor]:
        std = (bn.running_var + bn.eps).sqrt()
        t = (bn.weight / std).reshape(-1, 1, 1, 1)
        return kernel * t, bn.bias - bn.running_mean * bn.weight / std

    @torch.no_grad()
    def reparameterize(self) -> None:
        k, b = self._fold(self.main[0].weight, self.main[1])
        if self.scale is not None:
            k1, b1 = self._fold(self.scale[0].weight, self.scale[1])
            p = self.k // 2
            k = k + F.pad(k1, [p, p, p, p])
            b = b + b1
        if self.identity is not None:
            per_group = self.cin // self.groups
            ident = torch.zeros(self.cout, per_group, self.k, self.k, device=k.device)
            for i in range(self.cout):
                ident[i, i % per_group, self.k // 2, self.k // 2] = 1.0
            ki, bi = self._fold(ident, self.identity)
            k, b = k + ki, b + bi
        conv = nn.Conv2d(self.cin, self.cout, self.k, self.stride, self.k // 2, groups=self.groups, bias=True)
        conv.weight.copy_(k)
        conv.bias.copy_(b)
        self.fused = conv
        self.main = self.scale = self.identity = None


def reparameterize_all(model: nn.Module) -> nn.Module:
    """Fold every RepConv of `model` into one convolution (in place, before export)."""
    for m in model.modules():
        if isinstance(m, RepConv):
            m.reparameterize()
    return model


class MobileOneUnit(nn.Module):
    """Depthwise 3x3 RepConv, HardSwish, pointwise 1x1 RepConv, HardSwish."""

    def __init__(self, cin: int, cout: int, stride: int = 1, act: str = "hardswish"):
        super().__init__()
        self.dw = RepConv(cin, cin, 3, stride, groups=cin)
        self.pw = RepConv(cin, cout, 1, 1)
        self.act = make_act(act)

    def forward(self, x):
        return self.act(self.pw(self.act(self.dw(x))))


class CoordAttention(nn.Module):
    """Coordinate attention: pooled along rows and along columns, a shared 1x1 conv, one gate per
    direction; it tells the network where along the image a thin vertical object lies."""

    def __init__(self, c: int, reduction: int = 8, act: str = "hardswish"):
        super().__init__()
        mid = max(8, c // reduction)
        self.conv = nn.Sequential(nn.Conv2d(c, mid, 1, bias=False), nn.BatchNorm2d(mid), make_act(act))
        self.gate_h = nn.Conv2d(mid, c, 1)
        self.gate_w = nn.Conv2d(mid, c, 1)

    def forward(self, x):
        n, c, h, w = x.shape
        ph = x.mean(dim=3, keepdim=True)  # n c h 1
        pw = x.mean(dim=2, keepdim=True).transpose(2, 3)  # n c w 1
        y = self.conv(torch.cat([ph, pw], dim=2))
        yh, yw = torch.split(y, [h, w], dim=2)
        return x * torch.sigmoid(self.gate_h(yh)) * torch.sigmoid(self.gate_w(yw.transpose(2, 3)))


class CBH(nn.Sequential):
    def __init__(self, cin, cout, k=1, stride=1, act: str = "hardswish"):
        super().__init__(nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout), make_act(act))


class YS3AMLite(nn.Module):
    STRIDE = 8

    def __init__(self, width: float = 1.0, num_classes: int = 1, act: str = "hardswish"):
        super().__init__()
        self.act_name = act
        c = [max(8, int(v * width)) for v in (16, 32, 64, 96, 128)]

        def mo(a, b, stride=1):
            return MobileOneUnit(a, b, stride, act)

        def ca(ch):
            return CoordAttention(ch, act=act)

        self.stem = CBH(3, c[0], 3, 2, act)  # /2
        self.s4 = nn.Sequential(mo(c[0], c[1], 2), ca(c[1]), mo(c[1], c[1]))
        self.s8 = nn.Sequential(mo(c[1], c[2], 2), ca(c[2]), mo(c[2], c[2]))
        self.s16 = nn.Sequential(mo(c[2], c[3], 2), ca(c[3]), mo(c[3], c[3]))
        self.s32 = nn.Sequential(mo(c[3], c[4], 2), ca(c[4]), mo(c[4], c[4]))
        self.lat32 = CBH(c[4], c[2], act=act)
        self.lat16 = CBH(c[3], c[2], act=act)
        self.lat8 = CBH(c[2], c[2], act=act)
        self.fuse = nn.Sequential(CBH(c[2], c[2], 3, act=act), CBH(c[2], c[2], 3, act=act))
        self.cls = nn.Conv2d(c[2], num_classes, 1)
        self.box = nn.Conv2d(c[2], 4, 1)
        nn.init.constant_(self.cls.bias, -4.0)  # start with few positives predicted

    def forward(self, x):
        f8 = self.s8(self.s4(self.stem(x)))
        f16 = self.s16(f8)
        f32 = self.s32(f16)
        p = self.lat16(f16) + F.interpolate(self.lat32(f32), size=f16.shape[-2:], mode="nearest")
        p = self.lat8(f8) + F.interpolate(p, size=f8.shape[-2:], mode="nearest")
        p = self.fuse(p)
        return self.cls(p), F.softplus(self.box(p)) * self.STRIDE  # logits (N,C,H,W), ltrb px (N,4,H,W)

    def reparameterize(self) -> YS3AMLite:
        return reparameterize_all(self)


class ExportHead(nn.Module):
    """[1, 4 + C, N] output (cx, cy, w, h in input pixels; sigmoid scores): the YOLOv8 layout."""

    def __init__(self, model: YS3AMLite):
        super().__init__()
        self.model = model

    def forward(self, x):
        logits, ltrb = self.model(x)
        n, c, h, w = logits.shape
        s = self.model.STRIDE
        ys = (torch.arange(h, dtype=x.dtype) + 0.5) * s
        xs = (torch.arange(w, dtype=x.dtype) + 0.5) * s
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        l, t, r, b = ltrb.unbind(1)
        x0, y0, x1, y1 = gx - l, gy - t, gx + r, gy + b
        boxes = torch.stack([(x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0], dim=1)
        return torch.cat([boxes, torch.sigmoid(logits)], dim=1).reshape(n, 4 + c, h * w)


class YS3AMLite0(nn.Module):
    """The field detector: EfficientNet-Lite0 (ImageNet weights, ReLU6) with our neck and head.

    Neck (the paper's ideas, kept): cross-scale fusion top-down from strides 32 and 16 into 8
    through re-parameterizable MobileOne units; coordinate attention on the fused stride-8 map (it
    localises thin, near-vertical objects along rows and columns); HardSwish in the neck and head
    (exported as x * clip(x + 3, 0, 6) / 6, see `HardSwishQ`, so it stays int8). Head: the same
    anchor-free stride-8 head as YS3AMLite, so targets, loss and export are shared.
    """

    STRIDE = 8

    def __init__(self, width: float = 1.0, num_classes: int = 1, act: str = "hardswish", pretrained: bool = True,
                 depth: int = 3):
        super().__init__()
        from ys3am_edge.train.backbone import EfficientNetLite0

        self.act_name = act
        self.backbone = EfficientNetLite0(depth)
        if pretrained:
            self.backbone.load_pretrained()
        c = max(16, int(64 * width))
        c8, c16 = self.backbone.channels[:2]
        self.lat32 = CBH(self.backbone.channels[2], c, act=act) if depth == 3 else None
        self.lat16 = CBH(c16, c, act=act)
        self.lat8 = CBH(c8, c, act=act)
        self.td16 = MobileOneUnit(c, c, 1, act)
        self.ca = CoordAttention(c, act=act)
        self.fuse = nn.Sequential(MobileOneUnit(c, c, 1, act), MobileOneUnit(c, c, 1, act))
        self.cls = nn.Conv2d(c, num_classes, 1)
        self.box = nn.Conv2d(c, 4, 1)
        nn.init.constant_(self.cls.bias, -4.0)

    def forward(self, x):
        f8, f16, *f32 = self.backbone(x)
        p16 = self.lat16(f16)
        if self.lat32 is not None:
            p16 = p16 + F.interpolate(self.lat32(f32[0]), size=f16.shape[-2:], mode="nearest")
        p16 = self.td16(p16)
        p8 = self.lat8(f8) + F.interpolate(p16, size=f8.shape[-2:], mode="nearest")
        p = self.fuse(self.ca(p8))
        return self.cls(p), F.softplus(self.box(p)) * self.STRIDE

    def head_parameters(self):
        return [p for n, p in self.named_parameters() if not n.startswith("backbone.")]

    def reparameterize(self) -> YS3AMLite0:
        return reparameterize_all(self)


ARCHS = ("lite0", "lite")  # lite0: pretrained EfficientNet-Lite0 backbone; lite: the from-scratch YS3AM-lite


CLASSES = ("asparagus_spear", "mother_stalk")  # class ids of the detector head; a 1-class head has the first


def build_detector(arch: str = "lite0", width: float = 1.0, act: str = "hardswish", pretrained: bool = True,
                   depth: int = 3, num_classes: int = 1):
    if arch == "lite0":
        return YS3AMLite0(width, num_classes, act=act, pretrained=pretrained, depth=depth)
    if arch == "lite":
        return YS3AMLite(width, num_classes, act=act)
    raise ValueError(f"detector arch {arch!r}: expected one of {', '.join(ARCHS)}")


class HardSwishQ(nn.Module):
    """HardSwish written as x * clip(x + 3, 0, 6) / 6 for export: the same function as
    nn.Hardswish, but as Add, Clip, Mul, Mul, which ORT's int8 QDQ graph runs as QLinearAdd (the
    Clip folds into its output range) and QLinearMul, instead of a float HardSigmoid island
    between DequantizeLinear and QuantizeLinear."""

    def forward(self, x):
        return x * torch.clamp(x + 3.0, 0.0, 6.0) * (1.0 / 6.0)


def load_head_weights(model: nn.Module, state: dict) -> None:
    """Load a checkpoint's weights; a head with more classes than the checkpoint's keeps the
    checkpoint's class rows and its own initialisation for the new ones (a spear-only detector
    fine-tuned into a spear + mother-stalk one starts from what it knows)."""
    own = model.state_dict()
    state = dict(state)
    for key in ("cls.weight", "cls.bias"):
        if key in state and key in own and state[key].shape[0] < own[key].shape[0]:
            grown = own[key].clone()
            grown[: state[key].shape[0]] = state[key]
            state[key] = grown
    model.load_state_dict(state)


def int8_friendly_activations(model: nn.Module) -> nn.Module:
    """Swap every nn.Hardswish for `HardSwishQ` (in place; same outputs)."""
    for name, child in model.named_children():
        if isinstance(child, nn.Hardswish):
            setattr(model, name, HardSwishQ())
        else:
            int8_friendly_activations(child)
    return model

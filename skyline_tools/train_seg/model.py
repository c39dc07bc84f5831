"""Sky segmenter: a ResNet-18 encoder (BasicBlock ×[2, 2, 2, 2], written here without
torchvision) and a light U-Net-style decoder with skip connections; one logit channel
for sky at the input resolution (thesis Ch. 3: "lightweight ResNet-18 ... from scratch").
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F


class ExportError(RuntimeError):
    pass


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.down = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(
                nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        idt = x if self.down is None else self.down(x)
        y = F.relu(self.bn1(self.conv1(x)), inplace=True)
        y = self.bn2(self.conv2(y))
        return F.relu(y + idt, inplace=True)


class ResNet18Encoder(nn.Module):
    """He et al. 2016, ResNet-18: stem 7×7/2 + max-pool, four stages of two BasicBlocks."""

    widths = (64, 128, 256, 512)

    def __init__(self) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(3, 64, 7, 2, 3, bias=False), nn.BatchNorm2d(64), nn.ReLU(inplace=True)
        )
        self.pool = nn.MaxPool2d(3, 2, 1)
        stages = []
        cin = 64
        for i, w in enumerate(self.widths):
            stages.append(nn.Sequential(BasicBlock(cin, w, 1 if i == 0 else 2), BasicBlock(w, w)))
            cin = w
        self.stages = nn.ModuleList(stages)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        s0 = self.stem(x)  # 1/2
        y = self.pool(s0)  # 1/4
        feats = [s0]
        for st in self.stages:
            y = st(y)
            feats.append(y)  # 1/4, 1/8, 1/16, 1/32
        return feats


class _Up(nn.Module):
    def __init__(self, cin: int, cskip: int, cout: int) -> None:
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(cin + cskip, cout, 3, 1, 1, bias=False),
            nn.BatchNorm2d(cout),
            nn.ReLU(inplace=True),
        )

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.conv(torch.cat([x, skip], dim=1))


class SkySegNet(nn.Module):
    """Input N×3×H×W normalised RGB; output N×1×H×W sky logits."""

    def __init__(self, dec: tuple[int, int, int, int] = (128, 64, 48, 32)) -> None:
        super().__init__()
        self.encoder = ResNet18Encoder()
        self.lat = nn.Conv2d(512, dec[0], 1)
        self.up3 = _Up(dec[0], 256, dec[0])
        self.up2 = _Up(dec[0], 128, dec[1])
        self.up1 = _Up(dec[1], 64, dec[2])
        self.up0 = _Up(dec[2], 64, dec[3])
        self.head = nn.Conv2d(dec[3], 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s0, s1, s2, s3, s4 = self.encoder(x)
        y = self.lat(s4)
        y = self.up3(y, s3)
        y = self.up2(y, s2)
        y = self.up1(y, s1)
        y = self.up0(y, s0)
        y = self.head(y)
        return F.interpolate(y, size=x.shape[-2:], mode="bilinear", align_corners=False)


def count_params(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


def weights_from_onnx(path: str | Path) -> dict[str, torch.Tensor]:
    """A SkySegNet state dict from an exported model, so that training can start from a
    shipped ONNX file whose torch weights were not kept. The export folds each batch norm
    into the convolution before it, so every BN comes back as an identity plus the folded
    bias (weight 1, running mean 0, running variance 1 − eps); train from it with
    `freeze_bn = true` (batch statistics would replace the folded scale). FP16 weights
    come back as float32. ONNX convolutions are matched to the torch ones in the order
    they run, and every shape is checked."""
    import onnx
    from onnx import numpy_helper

    try:
        m = onnx.load(str(path))
    except Exception as e:  # a truncated or foreign file
        raise ExportError(f"{path}: not a readable ONNX model ({e})") from None
    inits = {i.name: numpy_helper.to_array(i).astype(np.float32) for i in m.graph.initializer}
    onnx_convs = [n for n in m.graph.node if n.op_type == "Conv"]
    model = SkySegNet().eval()
    order: list[torch.nn.Conv2d] = []
    hooks = [
        c.register_forward_hook(lambda mod, _i, _o: order.append(mod))
        for c in model.modules()
        if isinstance(c, torch.nn.Conv2d)
    ]
    with torch.no_grad():
        model(torch.zeros(1, 3, 64, 64))
    for h in hooks:
        h.remove()
    if len(order) != len(onnx_convs):
        raise ExportError(f"{path}: {len(onnx_convs)} convolutions, the segmenter has {len(order)}")
    bn_after: dict[int, torch.nn.BatchNorm2d] = {}
    mods = list(model.modules())
    for a, b in zip(mods, mods[1:]):
        if isinstance(a, torch.nn.Conv2d) and isinstance(b, torch.nn.BatchNorm2d):
            bn_after[id(a)] = b
    with torch.no_grad():
        for conv, node in zip(order, onnx_convs):
            w = inits.get(node.input[1])
            b = inits.get(node.input[2]) if len(node.input) > 2 else None
            if w is None or tuple(w.shape) != tuple(conv.weight.shape):
                raise ExportError(f"{path}: convolution {node.name} does not match {conv}")
            conv.weight.copy_(torch.from_numpy(w))
            bias = torch.from_numpy(b) if b is not None else torch.zeros(conv.out_channels)
            bn = bn_after.get(id(conv))
            if bn is not None:
                bn.weight.fill_(1.0)
                bn.bias.copy_(bias)
                bn.running_mean.zero_()
                bn.running_var.fill_(1.0 - bn.eps)
            elif conv.bias is not None:
                conv.bias.copy_(bias)
            elif b is not None and np.any(b):
                raise ExportError(
                    f"{path}: {node.name} has a bias the segmenter has nowhere to put"
                )
    return model.state_dict()

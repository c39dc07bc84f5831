"""Sky segmenter: a ResNet-18 encoder (BasicBlock ×[2, 2, 2, 2], written here without
torchvision) and a light U-Net-style decoder with skip connections; one logit channel
for sky at the input resolution (thesis Ch. 3: "lightweight ResNet-18 ... from scratch").
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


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

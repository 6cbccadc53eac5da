"""PSPNet-style per-pixel image features (the pixel-wise fusion network, 3.1 and Fig. 3).

ResNet-18 trunk -> pyramid pooling module (average pooling to 1x1, 2x2, 3x3, 6x6 bins, a
1x1 conv per level, bilinear upsampling back and concatenation with the trunk map) ->
bottleneck conv -> x2 upsampling stages (bilinear + 3x3 conv + BN + PReLU) until the map is
the crop size -> 1x1 conv to ``out_channels``. The output has one feature vector per crop
pixel, which is what pixel-level fusion with the points needs.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from .resnet import ResNet18Trunk, bn_fuser, fuse_trunk_


class PyramidPooling(nn.Module):
    """Spatial pyramid pooling: input (B, C, h, w) -> (B, C + len(bins) * C_level, h, w)."""

    def __init__(self, c_in: int, bins: Sequence[int] = (1, 2, 3, 6), c_level: int | None = None) -> None:
        super().__init__()
        c_level = c_level or max(1, c_in // len(bins))
        self.bins = tuple(int(b) for b in bins)
        self.levels = nn.ModuleList(
            nn.Sequential(nn.AdaptiveAvgPool2d(b), nn.Conv2d(c_in, c_level, 1, bias=False), nn.ReLU(inplace=True))
            for b in self.bins)
        self.out_channels = c_in + len(self.bins) * c_level

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[-2:]
        pooled = [F.interpolate(lvl(x), size=(h, w), mode="bilinear", align_corners=False) for lvl in self.levels]
        return torch.cat([x] + pooled, dim=1)


class PSPUpsample(nn.Module):
    """x2 bilinear upsampling + 3x3 conv + BN + PReLU."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.conv = nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.PReLU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False))


class PSPNet(nn.Module):
    """Per-pixel features of an (B, C, S, S) crop -> (B, out_channels, S, S).

    Args:
        crop_size: S; the number of x2 upsampling stages is chosen so that the trunk's S/8
            map reaches S (a final bilinear resize covers sizes that are not 8 * 2^k).
        in_channels: image channels.
        trunk_widths: the ResNet-18 stage widths.
        bottleneck: channels after pyramid pooling.
        up_widths: channels of the upsampling stages (first, ..., last; the last is repeated
            when more stages are needed).
        out_channels: the per-pixel feature size handed to the fusion.
    """

    def __init__(self, crop_size: int, in_channels: int = 3, trunk_widths: Sequence[int] = (16, 32, 64, 64),
                 bottleneck: int = 64, up_widths: Sequence[int] = (32, 16, 16), out_channels: int = 32,
                 bins: Sequence[int] = (1, 2, 3, 6)) -> None:
        super().__init__()
        self.crop_size = int(crop_size)
        self.trunk = ResNet18Trunk(in_channels, trunk_widths)
        self.ppm = PyramidPooling(self.trunk.out_channels, bins)
        self.bottleneck = nn.Sequential(nn.Conv2d(self.ppm.out_channels, bottleneck, 1, bias=False),
                                        nn.BatchNorm2d(bottleneck), nn.ReLU(inplace=True), nn.Dropout2d(0.1))
        n_up = max(0, int(round(math.log2(self.crop_size / self.trunk.output_stride))))
        widths = list(up_widths)[:n_up] + [list(up_widths)[-1]] * max(0, n_up - len(up_widths))
        ups, c = [], bottleneck
        for w in widths:
            ups.append(PSPUpsample(c, int(w)))
            c = int(w)
        self.up = nn.Sequential(*ups)
        self.head = nn.Conv2d(c, out_channels, 1)
        self.out_channels = int(out_channels)

    @torch.no_grad()
    def fuse_for_inference_(self) -> "PSPNet":
        """In place, inference only: fold BatchNorms into the preceding convs (torch.fx) and
        use channels-last memory (faster oneDNN convs on the CPU). Same outputs to float
        rounding; the state dict no longer matches the training layout."""
        fuse = bn_fuser()
        self.eval()
        fuse_trunk_(self.trunk)
        self.bottleneck = fuse(self.bottleneck)
        self.up = nn.Sequential(*[fuse(u) for u in self.up])
        self.to(memory_format=torch.channels_last)
        self.channels_last = True
        return self

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if getattr(self, "channels_last", False):
            x = x.contiguous(memory_format=torch.channels_last)
        f = self.bottleneck(self.ppm(self.trunk(x)))
        f = self.up(f)
        if f.shape[-1] != self.crop_size or f.shape[-2] != self.crop_size:
            f = F.interpolate(f, size=(self.crop_size, self.crop_size), mode="bilinear", align_corners=False)
        return self.head(f)

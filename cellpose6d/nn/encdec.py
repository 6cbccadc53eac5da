"""Whole-image encoder-decoder for dense per-pixel predictions (scene-level segmentation).

Encoder: the ResNet-18-structured trunk (``nn/resnet.py``, strided variant with the stem
max-pool: stage outputs at strides 4, 8, 16, 32) plus PSPNet's pyramid pooling on the
deepest map (``nn/psp.py``). Decoder: U-Net-style x2 steps, each a bilinear upsampling to
the skip's size, concatenation with the skip and two 3x3 conv-BN-ReLU layers, down to the
stem's stride-2 map. Output: (B, out_channels, H/2, W/2) features for any H, W (odd sizes
are handled by resizing to each skip). :class:`InputSkipUp` takes a decoder's output on to
the input's resolution (stride 1).
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from .psp import PyramidPooling
from .resnet import ResNet18Trunk


def conv_bn_relu(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


class UpBlock(nn.Module):
    """Upsample ``x`` to the skip's size, concatenate, two 3x3 conv-BN-ReLU."""

    def __init__(self, c_in: int, c_skip: int, c_out: int) -> None:
        super().__init__()
        self.conv = nn.Sequential(conv_bn_relu(c_in + c_skip, c_out), conv_bn_relu(c_out, c_out))

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.conv(torch.cat([x, skip], dim=1))


class InputSkipUp(nn.Module):
    """One more decoder step to the input's full resolution, for thin structures the stride-2
    map loses: features ``x`` (B, c_in, h, w) and the input image, joined as a U-Net joins a
    skip, then one 3x3 conv-BN-ReLU. The join is the sum of the features' 1x1 projection,
    upsampled bilinearly, and a 3x3 conv of the image (BN on both, then ReLU): a concatenation
    followed by a conv, with the features' part computed at their own, coarser resolution
    (projection and bilinear upsampling commute) so that only ``c_out`` channels are upsampled.
    Few channels: it runs on every input pixel.
    (B, c_in, h, w), image (B, c_img, H, W) -> (B, c_out, H, W)."""

    def __init__(self, c_in: int, c_img: int, c_out: int = 8) -> None:
        super().__init__()
        self.proj = nn.Sequential(nn.Conv2d(c_in, c_out, 1, bias=False), nn.BatchNorm2d(c_out))
        self.skip = nn.Sequential(nn.Conv2d(c_img, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out))
        self.conv = conv_bn_relu(c_out, c_out)
        self.out_channels = c_out

    def forward(self, x: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
        y = F.interpolate(self.proj(x), size=image.shape[-2:], mode="bilinear", align_corners=False)
        return self.conv(F.relu(y + self.skip(image)))


class EncoderDecoder(nn.Module):
    """Args:
        in_channels: input image channels.
        widths: the four trunk stage widths (ResNet-18 structure, two BasicBlocks each).
        dec_widths: decoder widths at strides 16, 8, 4, 2.
        ppm_bins: pyramid pooling bins on the stride-32 map (empty = none).
    Input (B, in_channels, H, W) float32 -> (B, dec_widths[-1], ceil(H/2), ceil(W/2)).
    """

    def __init__(self, in_channels: int, widths: Sequence[int] = (24, 32, 64, 96),
                 dec_widths: Sequence[int] = (64, 48, 32, 24), ppm_bins: Sequence[int] = (1, 2, 4)) -> None:
        super().__init__()
        self.trunk = ResNet18Trunk(in_channels, widths, dilate_last=False, stem_pool=True)
        w = [int(x) for x in widths]
        self.ppm = PyramidPooling(w[3], ppm_bins, c_level=w[3] // 4) if ppm_bins else None
        c = self.ppm.out_channels if self.ppm is not None else w[3]
        d = [int(x) for x in dec_widths]
        self.up16 = UpBlock(c, w[2], d[0])
        self.up8 = UpBlock(d[0], w[1], d[1])
        self.up4 = UpBlock(d[1], w[0], d[2])
        self.up2 = UpBlock(d[2], w[0], d[3])
        self.out_channels = d[3]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        t = self.trunk
        s2 = t.stem[2](t.stem[1](t.stem[0](x)))  # stem conv-BN-ReLU, stride 2
        s4 = t.layer1(t.stem[3](s2))
        s8 = t.layer2(s4)
        s16 = t.layer3(s8)
        s32 = t.layer4(s16)
        if self.ppm is not None:
            s32 = self.ppm(s32)
        y = self.up16(s32, s16)
        y = self.up8(y, s8)
        y = self.up4(y, s4)
        return self.up2(y, s2)
